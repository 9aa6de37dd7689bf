"""The typed config tree: one generic reader, writer and override for every config dataclass."""

import dataclasses
import json
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mwmjax import config
from mwmjax.diffusion import SamplerConfig
from mwmjax.errors import MWMError
from mwmjax.planning.cem import CEMConfig
from mwmjax.train.acc import ACCConfig
from mwmjax.train.config import RunConfig, load_config

ROOT = Path(__file__).resolve().parents[1]
YAMLS = sorted((ROOT / "experiments" / "configs").glob("*.yaml")) + sorted((ROOT / "mwmjax" / "configs").glob("*.yaml"))


def leaves(cfg, prefix=""):
    """(dotted path, value) of every non-config field in a config tree."""
    for f in dataclasses.fields(cfg):
        v, path = getattr(cfg, f.name), prefix + f.name
        if dataclasses.is_dataclass(v):
            yield from leaves(v, path + ".")
        else:
            yield path, v


@pytest.mark.parametrize("path", YAMLS, ids=lambda p: p.name)
def test_every_shipped_yaml_loads_and_round_trips(path):
    cfg = load_config(path)
    again = config.from_dict(RunConfig, json.loads(json.dumps(config.to_dict(cfg))))
    assert again == cfg
    hash(again)  # frozen all the way down: usable as a static jit argument


def test_yaml_values_reach_the_dataclasses():
    cfg = load_config(ROOT / "experiments" / "configs" / "acc_xl_scand.yaml")
    assert (cfg.model.depth, cfg.model.hidden_size, cfg.model.dtype) == (28, 1152, "bfloat16")  # the preset, expanded
    assert cfg.acc.lora.r == 64 and cfg.acc.lora.target_modules == ("adaLN_modulation.1",) and cfg.acc.devices == 0
    assert cfg.tokenizer.kind == "vae" and cfg.tokenizer.vae_path == "/path/to/sd-vae-ft-ema"
    assert cfg.init.nwm == "/path/to/cdit_xl_100000.pth.tar" and cfg.init.which == "ema"
    demo = load_config("demo_acc")  # a config shipped inside the package, by name
    assert demo.acc.train_steps == 5 and demo.data.sim.num_traj == 64 and demo.acc.lora.alpha == 4.0


def test_every_field_is_settable_by_its_dotted_path():
    """A new knob needs no wiring: every leaf of the tree is reachable from YAML and --set."""
    base = RunConfig()
    paths = dict(leaves(base))
    assert "acc.lpips_scale" in paths and "data.sim.traj_len" in paths
    for path, value in paths.items():
        cfg = config.with_value(base, path, value)
        assert cfg == base, path
        section = config.to_dict(cfg)
        for k in path.split("."):
            section = section[k]
        assert section == config.to_dict(value), path
    cfg = config.override(base, "acc.lpips_scale='[0,255]'", "data.sim.world_seed=3")
    assert cfg.acc.lpips_scale == "[0,255]" and cfg.data.sim.world == 3
    # a nested config with a `parse` is set by its text (the planner's sampler as "ddim25")
    assert config.override(CEMConfig(), "sampler=ddim25").sampler == SamplerConfig("ddim", 25)


def test_yaml_looseness_is_converted_and_nonsense_refused():
    cfg = config.override(RunConfig(), "acc.lr=1e-4", "train.steps=2e3", "acc.clip_norm=null", "model.mlp_ratio=2",
                          "acc.lora.target_modules=[a, b]")
    assert cfg.acc.lr == 1e-4 and cfg.train.steps == 2000 and cfg.acc.clip_norm is None
    assert cfg.model.mlp_ratio == 2.0 and isinstance(cfg.model.mlp_ratio, float) and cfg.acc.lora.target_modules == ("a", "b")
    for bad, match in (("acc.lr=fast", "acc.lr.*not a number"), ("train.steps=1.5", "train.steps.*integer"),
                       ("train.fsdp=1", "true or false"), ("acc.loss=l3", "loss must be one of"),
                       ("model.num_heads=5", "not divisible"), ("acc.lora.rank=4", "'acc.lora.rank'.*alpha, dropout, r"),
                       ("acc.lr", "dotted.path=value"), ("acc.lr.x=1", "not a section")):
        with pytest.raises(MWMError, match=match):
            config.override(cfg, bad)


def test_unknown_keys_name_themselves_and_the_valid_ones(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("acc: {lr: 1.0e-4, lpips_scael: '[0,255]'}\n")
    with pytest.raises(MWMError, match=r"\['lpips_scael'\] in config acc .*; valid keys: .*lpips_scale"):
        load_config(p)
    p.write_text("lora: {r: 4}\n")  # moved under acc: the old place is refused, not ignored
    with pytest.raises(MWMError, match=r"\['lora'\] in config RunConfig"):
        load_config(p)
    p.write_text("model: {preset: CDiT-XXL/2}\n")
    with pytest.raises(MWMError, match="unknown CDiT preset"):
        load_config(p)
    with pytest.raises(MWMError, match="neither a file nor a shipped config"):
        load_config("no_such_config")


@settings(max_examples=40, deadline=None)
@given(lr=st.floats(1e-7, 1.0), r=st.integers(1, 128), steps=st.integers(1, 10**6),
       state=st.sampled_from(["ic", "x0"]), clip=st.one_of(st.none(), st.floats(0.1, 100.0)))
def test_override_then_save_then_load_is_the_identity(lr, r, steps, state, clip):
    cfg = config.override(RunConfig(), f"acc.lr={lr!r}", f"acc.lora.r={r}", f"acc.steps={steps}",
                          f"acc.context_state={state}", f"acc.clip_norm={'null' if clip is None else repr(clip)}")
    assert (cfg.acc.lr, cfg.acc.lora.r, cfg.acc.steps, cfg.acc.context_state, cfg.acc.clip_norm) == (lr, r, steps, state, clip)
    assert config.from_dict(RunConfig, json.loads(json.dumps(config.to_dict(cfg)))) == cfg
    assert config.from_dict(ACCConfig, config.to_dict(cfg.acc)) == cfg.acc


def test_sim_splits_and_more_held_out_trajectories():
    import numpy as np

    from mwmjax.train.config import dataset

    cfg = config.override(load_config(Path(__file__).resolve().parents[1] / "experiments" / "configs" / "tiny_stage1.yaml"),
                          "data.sim={seed: 3, num_traj: 8, traj_len: 12}", "data.image_size=16")
    train, _ = dataset(cfg.data, "train")
    test, spec = dataset(cfg.data, "test")
    more, _ = dataset(cfg.data, "test", num_traj=6)
    assert (train.num_trajectories, test.num_trajectories, more.num_trajectories) == (8, 4, 6)
    assert spec.name == "sim"
    # held out: another operator drives (its first pose track is not the training one's)
    assert not np.allclose(train.poses(0), more.poses(0))
    nwm = config.override(cfg, "data.source=nwm", "data.root=/nonexistent")
    with pytest.raises(MWMError, match="built-in world"):
        dataset(nwm.data, "test", num_traj=6)
    with pytest.raises(MWMError, match="num_traj"):
        dataset(cfg.data, "test", num_traj=0)


def test_the_stage_registry_and_the_run_config_name_the_same_stages_and_sections():
    """A stage is an entry of mwmjax.train.stages.STAGES and its section's field of RunConfig:
    the run config accepts exactly the registry's stage names, and each entry's section is a
    config section whose training length and batch size the driver reads."""
    from mwmjax.train import config as C
    from mwmjax.train.stages import STAGES

    assert set(C.STAGES) == set(STAGES)
    sections = {f.name: f.default for f in dataclasses.fields(RunConfig)}
    for name, entry in STAGES.items():
        assert entry.section in sections, f"stage {name}: RunConfig has no section {entry.section!r}"
        section = sections[entry.section]
        assert dataclasses.is_dataclass(section) and {"steps", "batch_size"} <= {f.name for f in dataclasses.fields(section)}
        assert RunConfig(stage=name).stage == name
    with pytest.raises(ValueError, match="stage must be one of"):
        RunConfig(stage="stage2")
