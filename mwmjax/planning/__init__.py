"""Planning with a world model: NWM's CEM planner and the ranking of given candidates, each one
compiled graph over the same rollouts and scorers.

    rollout   rollouts of a world model, keys, and `score_rollouts` (the candidates' one path)
    scorers   what a plan maximises: −LPIPS to a goal image, pose, pixel and function scorers
    cem       CEMConfig, ROBOT_CEM, cem_plan and Planner (compiled ahead of time for one shape)
    rank      RankConfig, rank and Ranker

Executing a plan (its poses in the world, the action between two poses) is plane geometry:
`mwmjax.geometry`. Compilation ahead of time and trace counts: `mwmjax.compilation`.
"""
