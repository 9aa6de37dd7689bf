"""The built-in world: a procedural indoor grid world (`mwmjax.sim.world`), a JAX ray caster
(`mwmjax.sim.render`), a planar robot with NWM's action convention (`mwmjax.sim.robot`) and
recordings of a scripted operator driving it (`mwmjax.sim.synth`). (No re-exports here: `render` is both a module and its
main function, and re-exporting the function would shadow the module.)"""
