"""Models by name and composed from parts: the shipped names (mwmjax.shipped), `--adapter` on the
commands that take a model, `mwm model merge` and `mwm model info`."""

import hashlib
import json
from pathlib import Path

import jax
import numpy as np
import pytest
import yaml

from mwmjax import lora, shipped
from mwmjax.checkpoints import peft
from mwmjax.cli import build_parser, main
from mwmjax.commands import eval as eval_cmd
from mwmjax.errors import MWMError
from mwmjax.model import load_model, save_model

ASSETS = Path(__file__).resolve().parents[1] / "mwmjax" / "assets"
W64, W64_ADAPTER = ASSETS / "world64" / "stage1.safetensors", ASSETS / "world64" / "acc_adapter"
DEMO, DEMO_ADAPTER = ASSETS / "demo" / "stage1.safetensors", ASSETS / "demo" / "acc_adapter"


def leaves(wm) -> dict:
    """{path: numpy array} of a model's CDiT and tokenizer parameters."""
    tree = {"params": wm.params, "tok": wm.tok_params or {}}
    return {jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def assert_bit_equal(a, b):
    la, lb = leaves(a), leaves(b)
    assert la.keys() == lb.keys()
    for k in la:
        assert la[k].dtype == lb[k].dtype and np.array_equal(la[k], lb[k]), k
    assert (a.cfg, a.tok_cfg, a.spec) == (b.cfg, b.tok_cfg, b.spec)


def eval_args(*extra: str):
    """The parsed command line of `mwm eval nav` with the given model options."""
    return build_parser().parse_args(["eval", "nav", *extra, "--lpips-weights", "random", "--out", "unused"])


def test_shipped_names_resolve_to_the_files_in_the_package():
    s1, mwm = shipped.resolve("world64:stage1"), shipped.resolve("world64:mwm")
    assert (s1.base, s1.adapters) == (W64, ())
    assert (mwm.base, mwm.adapters) == (W64, (W64_ADAPTER,))
    assert shipped.resolve("demo:mwm").adapters == (DEMO_ADAPTER,)
    assert shipped.resolve(str(DEMO), DEMO_ADAPTER) == shipped.ModelRef(str(DEMO), DEMO, (DEMO_ADAPTER,))


def test_world64_mwm_is_stage1_with_its_adapter_merged():
    base, extra = load_model("world64:stage1")
    assert_bit_equal(base, load_model(W64)[0])
    assert extra["step"] == 12000 and "adapters" not in extra
    adapters, cfg = peft.load_peft(W64_ADAPTER, base.params)  # the merge written out by hand
    expected = base.replace(params=lora.merge(base.params, adapters, cfg))
    mwm, mwm_extra = load_model("world64:mwm")
    assert_bit_equal(mwm, expected)
    assert mwm_extra["adapters"] == [str(W64_ADAPTER)]
    ada = "['params']['blocks']['adaLN_modulation']['kernel']"
    assert not np.array_equal(leaves(mwm)[ada], leaves(base)[ada])


def test_adapter_flag_equals_merge_then_load(tmp_path, capsys):
    out = tmp_path / "merged" / "mwm.safetensors"
    assert main(["model", "merge", "world64:stage1", str(W64_ADAPTER), str(out)]) == 0
    assert str(out) in capsys.readouterr().out
    merged, extra = load_model(out)
    flag = eval_cmd.load_model(eval_args("--model", "world64:stage1", "--adapter", str(W64_ADAPTER)))
    assert_bit_equal(flag, merged)
    assert_bit_equal(load_model("world64:mwm")[0], merged)
    assert extra["adapters"] == [str(W64_ADAPTER)] and extra["step"] == 12000  # the base's record, and the merge


def test_adapters_compose_in_order(tmp_path):
    """A shipped name with its adapter plus --adapter: both merged, as two merges in a row."""
    base, _ = load_model(DEMO)
    by_hand = base
    for d in (DEMO_ADAPTER, ASSETS / "demo" / "acc_l2_adapter"):
        a, c = peft.load_peft(d, by_hand.params)
        by_hand = by_hand.replace(params=lora.merge(by_hand.params, a, c))
    flag = eval_cmd.load_model(eval_args("--model", "demo:mwm", "--adapter", str(ASSETS / "demo" / "acc_l2_adapter")))
    assert_bit_equal(flag, by_hand)


def test_unknown_name_lists_the_known_ones(tmp_path, capsys):
    with pytest.raises(MWMError, match="unknown model name 'world64:nope'; shipped models: world64:stage1, world64:mwm"):
        load_model("world64:nope")
    assert main(["eval", "nav", "--model", "world64:nope", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "argument --model: unknown model name 'world64:nope'" in err and all(n in err for n in shipped.MODELS)


def test_bad_adapter_and_model_paths_say_what_to_pass(tmp_path, capsys):
    for bad, says in ((tmp_path / "nowhere", "adapter .*nowhere does not exist; pass a peft adapter folder"),
                      (W64, "is a file; pass a peft adapter folder"),
                      (tmp_path, "lacks adapter_config.json and adapter_model.safetensors; pass a peft adapter")):
        with pytest.raises(MWMError, match=says):
            load_model(DEMO, adapter=bad)
        assert main(["eval", "nav", "--model", str(DEMO), "--adapter", str(bad), "--out", str(tmp_path)]) == 2
        assert "argument --adapter:" in capsys.readouterr().err
    with pytest.raises(MWMError, match="is a peft adapter folder, not a world model: pass it as the adapter"):
        load_model(W64_ADAPTER)
    with pytest.raises(MWMError, match="part of a peft adapter, not a world model"):
        load_model(W64_ADAPTER / "adapter_model.safetensors")
    with pytest.raises(MWMError, match="does not exist; pass a world model file .* or a shipped name: world64:stage1"):
        load_model(tmp_path / "m.safetensors")
    # an adapter trained on another base: the shapes say so
    with pytest.raises(MWMError, match="adapter for blocks.0.adaLN_modulation.1 has A"):
        load_model("world64:stage1", adapter=DEMO_ADAPTER)


def test_merge_keeps_an_existing_file_unless_told(tmp_path, capsys):
    out = tmp_path / "m.safetensors"
    out.write_bytes(b"keep me")
    assert main(["model", "merge", "demo:stage1", str(DEMO_ADAPTER), str(out)]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err and out.read_bytes() == b"keep me"
    assert main(["model", "merge", "demo:stage1", str(DEMO_ADAPTER), str(out), "--overwrite"]) == 0
    assert_bit_equal(load_model(out)[0], load_model("demo:mwm")[0])
    assert main(["model", "merge", "demo:stage1", str(DEMO_ADAPTER), str(tmp_path)]) == 2  # a folder is no OUT
    assert "is a folder" in capsys.readouterr().err


def test_info_prints_architecture_tokenizer_dataset_training_and_checksums(tmp_path, capsys):
    assert main(["model", "info", "world64:mwm", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    wm, extra = load_model(W64)
    manifest = json.loads((ASSETS / "world64" / "manifest.json").read_text())
    assert info["model"] == "world64:mwm" and info["file"] == str(W64)
    assert info["sha256"] == hashlib.sha256(W64.read_bytes()).hexdigest() and info["bytes"] == W64.stat().st_size
    assert info["architecture"]["cdit"] == wm.cfg.to_dict() and info["architecture"]["cdit"]["hidden_size"] == 192
    # 8.3 M parameters, as the manifest says; counted here from the arrays
    n = sum(a.size for k, a in leaves(wm).items() if k.startswith("['params']"))
    assert info["architecture"]["parameters"] == n and round(n / 1e6, 1) == 8.3 and "8.3 M parameters" in manifest["what"]
    assert info["tokenizer"]["kind"] == "vae" and info["tokenizer"]["parameters"] > 0
    assert info["dataset_spec"]["name"] == "sim" and info["dataset_spec"]["metric_waypoint_spacing"] == wm.spec.metric_waypoint_spacing
    assert info["training"]["stage"] == "stage1" and info["training"]["step"] == 12000
    assert info["training"]["config"] == extra["config"] and info["training"]["config"]["model"]["depth"] == 8
    [a] = info["adapters"]
    assert a["folder"] == str(W64_ADAPTER) and (a["r"], a["alpha"]) == (16, 4.0)
    assert a["sha256"] == manifest["acc"]["adapter_sha256"]
    # the YAML form holds the same
    assert main(["model", "info", "world64:mwm"]) == 0
    assert yaml.safe_load(capsys.readouterr().out) == info
    # a merged file records its adapter
    out = tmp_path / "m.safetensors"
    save_model(out, *load_model("demo:mwm"))
    assert main(["model", "info", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["training"]["merged_adapters"] == [str(DEMO_ADAPTER)]


def test_a_run_config_takes_a_shipped_name_as_its_base():
    from mwmjax.config import override
    from mwmjax.train.builders import base_model
    from mwmjax.train.config import load_config

    cfg = override(load_config("world64_acc"), "init.world_model=world64:stage1")
    assert_bit_equal(base_model(cfg.init, cfg.model, cfg.tokenizer, cfg.data.dataset), load_model(W64)[0])
