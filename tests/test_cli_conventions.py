"""The command line's conventions (mwmjax/commands/options.py): every option has help that shows
its default, metavars follow the types, bad values fail before anything loads, bare `mwm` is a
usage error, and config typos name their file and the key meant."""

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from mwmjax.cli import build_parser, main
from mwmjax.commands.options import FieldDefault, HelpFormatter, show

ROOT = Path(__file__).resolve().parents[1]
DEMO = str(ROOT / "mwmjax" / "assets" / "demo" / "stage1.safetensors")
TINY = ROOT / "experiments" / "configs" / "tiny_stage1.yaml"
SKIP = (argparse._HelpAction, argparse._VersionAction, argparse._SubParsersAction)


def parsers(p=None, path=("mwm",)):
    """(command words, parser) for `mwm` and every sub-command under it."""
    p = p or build_parser()
    yield path, p
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield from parsers(sub, path + (name,))


def options():
    """(command, action, its help as printed, its metavar) for every option of every command."""
    for path, p in parsers():
        fmt = p._get_formatter()
        assert isinstance(fmt, HelpFormatter), f"{' '.join(path)} does not use the shared help format"
        for a in p._actions:
            if isinstance(a, SKIP):
                continue
            text = fmt._expand_help(a) if a.help else ""
            default = (fmt._get_default_metavar_for_optional if a.option_strings else
                       fmt._get_default_metavar_for_positional)(a)
            metavar = fmt._metavar_formatter(a, default)(1)[0] if a.nargs != 0 else None
            yield " ".join(path), a, text, metavar


def test_every_option_has_help_and_shows_its_default():
    seen = 0
    for cmd, a, text, _ in options():
        seen += 1
        name = f"{cmd} {'/'.join(a.option_strings) or a.dest}"
        assert text.strip(), f"{name} has no help"
        if a.nargs == 0 or a.required:  # a flag is off unless given; a required option has no default
            continue
        linked = getattr(a, "shown_default", None)
        if linked is not None:
            assert f"(default: {linked})" in text, name
        elif a.default == []:  # an option to repeat
            assert "(default: none)" in text, name
        elif a.default not in (None, argparse.SUPPRESS):
            assert f"(default: {show(a.default)})" in text, f"{name}: default {a.default!r} not in help {text!r}"
        else:  # None: the help says what leaving it out does
            assert "default:" in text, f"{name}: help does not say what its absence means: {text!r}"
    assert seen > 150


def test_defaults_shown_are_the_libraries():
    from mwmjax.evaluate import NavConfig, RolloutEvalConfig
    from mwmjax.planning.cem import ROBOT_CEM, CEMConfig
    from mwmjax.serve.config import ServeConfig

    helps = {(cmd, a.option_strings[0]): text for cmd, a, text, _ in options() if a.option_strings}
    cases = {("mwm eval plan", "--num-samples"): CEMConfig().num_samples,
             ("mwm eval plan", "--iterations"): CEMConfig().iterations,
             ("mwm eval nav", "--iterations"): ROBOT_CEM.iterations, ("mwm serve", "--repeats"): ROBOT_CEM.repeats,
             ("mwm serve", "--port"): ServeConfig().port, ("mwm serve", "--host"): ServeConfig().host,
             ("mwm serve", "--batch-sizes"): ",".join(map(str, ServeConfig().batch_sizes)),
             ("mwm serve", "--max-body-mb"): ServeConfig().max_body_bytes / 2**20,
             ("mwm eval nav", "--episodes"): NavConfig().episodes,
             ("mwm eval rollout", "--samplers"): ",".join(s.text for s in RolloutEvalConfig().samplers),
             ("mwm eval plan", "--sampler"): "ddim5"}
    assert CEMConfig().iterations != ROBOT_CEM.iterations  # the two presets are told apart
    for key, value in cases.items():
        assert f"(default: {value})" in helps[key], (key, helps[key])
    assert "(default: 8765)" in helps[("mwm serve", "--port")]
    with pytest.raises(AttributeError):  # a link to a field that does not exist fails, not shows nothing
        str(FieldDefault("mwmjax.planning.cem:CEMConfig", "num_sample"))


def test_metavars_are_consistent():
    by_dest = {}
    for cmd, a, _, metavar in options():
        if metavar is None:
            continue
        name = f"{cmd} {'/'.join(a.option_strings) or a.dest}"
        if a.type is int and not a.choices:
            assert metavar == "N" or a.metavar, name
        if a.type is float:
            assert metavar == "X" or a.metavar, name
        assert "_" not in metavar, f"{name}: metavar {metavar!r} (derived from the option name)"
        if a.option_strings and a.nargs is None:  # single values (ingest's --image-size takes W H)
            by_dest.setdefault(a.option_strings[0], {}).setdefault(metavar, []).append(cmd)
    mixed = {opt: m for opt, m in by_dest.items() if len(m) > 1}
    assert not mixed, f"options with different metavars across commands: {mixed}"


def test_help_prints_defaults(capsys):
    assert main(["serve", "--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())  # help wraps its lines
    assert "--port N" in out and "(default: 8765)" in out and "--model MODEL" in out and "--adapter DIR" in out


def test_bare_mwm_prints_usage_and_exits_2():
    r = subprocess.run([sys.executable, "-m", "mwmjax.cli"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 2 and r.stderr.startswith("usage: mwm") and "eval" in r.stderr and r.stdout == ""
    for group in (["eval"], ["data"], ["model"], ["train"]):
        assert main(group) == 2


@pytest.fixture
def nothing_loads(monkeypatch):
    """Loading a model, a dataset or LPIPS weights fails the test."""
    import mwmjax.data.nwm_format
    import mwmjax.lpips
    import mwmjax.model

    calls = []

    def loader(name):
        def f(*a, **k):
            calls.append(name)
            raise AssertionError(f"{name} was loaded before the options were checked")
        return f

    monkeypatch.setattr(mwmjax.model, "load_model", loader("model"))
    monkeypatch.setattr(mwmjax.lpips, "load_lpips", loader("lpips"))
    monkeypatch.setattr(mwmjax.data.nwm_format, "NWMFolderDataset", loader("dataset"))
    return calls


@pytest.mark.parametrize("argv, says", [
    (["eval", "nav", "--modes", "sideways"], r"argument --modes: invalid choice 'sideways' \(choose from open, closed\)"),
    (["eval", "rollout", "--data", "{data}", "--modes", "rollout,up"], r"invalid choice 'up' \(choose from rollout, time\)"),
    (["eval", "plan", "--data", "{data}", "--sampler", "ddim0"], "argument --sampler: sampler steps must be >= 1"),
    (["eval", "rollout", "--data", "{data}", "--samplers", "ddim5,euler"], "cannot parse sampler 'euler'"),
    (["eval", "plan", "--data", "{data}", "--cem-mu", "0,1"], "expected 3 comma-separated numbers"),
    (["eval", "plan", "--data", "{data}", "--dataset", "nowhere_dataset"], "unknown dataset 'nowhere_dataset'"),
    (["eval", "plan", "--data", "{data}/missing"], "dataset folder .*missing does not exist; pass an NWM-format folder"),
    (["eval", "rollout", "--data", "{data}", "--inception-weights", "{data}/x.pth"], "Inception weights .* does not exist"),
    (["serve", "--batch-sizes", "4,x"], "argument --batch-sizes"),
    # checked by the library's configs, which are built before anything loads
    (["eval", "plan", "--data", "{data}", "--num-samples", "1"], "CEM needs num_samples >= 2"),
    (["eval", "rank", "--data", "{data}", "--num-candidates", "1"], "rank eval needs num_candidates >= 2"),
    (["eval", "rollout", "--data", "{data}", "--batch-size", "0"], "batch_size must be >= 1"),
    (["serve", "--batch-sizes", "4,2"], "batch_sizes must be increasing"),
])
def test_bad_values_fail_before_anything_loads(argv, says, nothing_loads, tmp_path, capsys):
    import re

    argv = [x.replace("{data}", str(tmp_path)) for x in argv]
    extra = ["--model", DEMO, "--lpips-weights", "random"] + (["--out", str(tmp_path / "o")] if argv[0] == "eval" else [])
    assert main(argv + extra) == 2
    err = capsys.readouterr().err
    assert re.search(says, err), err
    assert nothing_loads == []


def test_missing_lpips_weights_are_reported_before_the_model_loads(monkeypatch, tmp_path, capsys):
    import mwmjax.model

    monkeypatch.setenv("MWM_HOME", str(tmp_path / "empty_home"))
    monkeypatch.setattr(mwmjax.model, "load_model", lambda *a, **k: pytest.fail("the model loaded first"))
    assert main(["eval", "plan", "--model", DEMO, "--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "run `mwm weights fetch lpips`" in capsys.readouterr().err


def test_a_config_typo_names_the_file_and_the_key_meant(tmp_path, capsys):
    cfg = tmp_path / "typo.yaml"
    cfg.write_text(TINY.read_text().replace("train: {", "train: {lrr: 0.001, ", 1))
    assert main(["train", "stage1", "--config", str(cfg), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert f"{cfg}: unknown fields ['lrr'] in config train (did you mean 'train.lr'?)" in err, err
    assert main(["train", "stage1", "--config", str(TINY), "--out", str(tmp_path / "r"), "--set", "train.lrr=1"]) == 2
    assert "override 'train.lrr=1': unknown config key 'train.lrr' (did you mean 'train.lr'?)" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()  # nothing ran
