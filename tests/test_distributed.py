"""Runs of several processes (mwmjax.distributed): how a process joins one (flags, environment,
cluster detection, the errors), and — with two processes on 127.0.0.1, each with one CPU device
— training, resuming, sweeping and evaluating as one process does, process 0 alone writing, and
a dead process ending the run within the heartbeat bound.

Two processes of one device each are compared with one process of 2 host devices, and equal it
exactly: the same mesh runs the same partitioned program, and the only values added across
devices are pairs (the gradient and metric sums over the two halves of a batch), which float
addition gives alike in either order. (Against one device they would agree to float tolerance.)"""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mwmjax import distributed as D
from mwmjax.cli import main
from mwmjax.errors import MWMError

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "experiments" / "configs" / "tiny_stage1.yaml"
NO_ENV: dict = {}


def test_nothing_set_is_one_process():
    assert D.plan(D.Launch(), NO_ENV) is None
    assert D.initialize(D.Launch(), NO_ENV) is False


def test_flags_and_environment_give_the_settings_and_flags_win():
    env = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:8476", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "3"}
    assert D.plan(D.Launch(), env) == {"coordinator_address": "10.0.0.1:8476", "num_processes": 4, "process_id": 3}
    assert D.plan(D.Launch(process_id=1), env)["process_id"] == 1
    assert D.plan(D.Launch("127.0.0.1:1234", 2, 0), NO_ENV) == {
        "coordinator_address": "127.0.0.1:1234", "num_processes": 2, "process_id": 0}


@pytest.mark.parametrize("launch, env, missing", [
    (D.Launch("127.0.0.1:1234", process_id=0), NO_ENV, "--num-processes (or JAX_NUM_PROCESSES)"),
    (D.Launch(num_processes=2, process_id=0), NO_ENV, "--coordinator (or JAX_COORDINATOR_ADDRESS)"),
    (D.Launch(), {"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "2"}, "--process-id (or JAX_PROCESS_ID)"),
])
def test_a_missing_setting_is_named(launch, env, missing):
    with pytest.raises(MWMError, match=r"needs .*" + missing.replace("(", r"\(").replace(")", r"\)")):
        D.plan(launch, env)


@pytest.mark.parametrize("launch, env, words", [
    (D.Launch("h:1", 2, 2), NO_ENV, "0..1"),
    (D.Launch("h:1", 0, 0), NO_ENV, "at least 1"),
    (D.Launch(), {"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "two", "JAX_PROCESS_ID": "0"},
     "JAX_NUM_PROCESSES='two' is not a whole number"),
    (D.Launch(), {"JAX_COORDINATOR_ADDRESS": "no-port", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "0"},
     "HOST:PORT"),
])
def test_bad_settings_say_what_is_wrong(launch, env, words):
    with pytest.raises(MWMError, match=words):
        D.plan(launch, env)


def test_clusters_are_left_to_jax_to_detect():
    slurm = {"SLURM_JOB_ID": "7", "SLURM_STEP_NODELIST": "n[1-2]", "SLURM_NTASKS": "2", "SLURM_PROCID": "1",
             "SLURM_LOCALID": "0"}
    assert D.detected_cluster(slurm) == "SLURM" and D.plan(D.Launch(), slurm) == {}
    assert D.detected_cluster(slurm | {"SLURM_NTASKS": "1"}) is None  # one task: one process
    ompi = {"OMPI_MCA_orte_hnp_uri": "1.0;tcp://10.0.0.1:1", "OMPI_COMM_WORLD_SIZE": "4"}
    assert D.detected_cluster(ompi) == "Open MPI" and D.plan(D.Launch(), ompi) == {}
    assert D.detected_cluster({"TPU_WORKER_HOSTNAMES": "t0,t1"}) == "TPU pod"
    assert D.detected_cluster({"TPU_WORKER_HOSTNAMES": "t0"}) is None
    # under a cluster a setting given is passed on and JAX detects the rest
    assert D.plan(D.Launch(process_id=1), slurm) == {"process_id": 1}
    # `auto` asks JAX to detect everything, wherever it runs
    assert D.plan(D.Launch("auto"), NO_ENV) == {}


def test_the_cli_names_the_missing_setting_before_anything_starts(tmp_path, capsys):
    rc = main(["train", "stage1", "--config", str(TINY), "--out", str(tmp_path / "r"),
               "--coordinator", "127.0.0.1:1", "--process-id", "0"])
    err = capsys.readouterr().err
    assert rc == 2 and "--num-processes (or JAX_NUM_PROCESSES)" in err, err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("args, words", [(["--num-processes", "0"], "whole number >= 1"),
                                         (["--process-id", "-1"], "whole number >= 0"),
                                         (["--coordinator", "localhost"], "HOST:PORT")])
def test_launch_flags_are_checked_when_parsed(tmp_path, capsys, args, words):
    for cmd in (["train", "stage1", "--config", str(TINY), "--out", str(tmp_path)],
                ["sweep", "stage1", "--config", str(TINY), "--out", str(tmp_path)]):
        assert main(cmd + args) == 2
        assert words in capsys.readouterr().err


def test_eval_nav_of_several_processes_needs_a_batch_size(tmp_path, capsys, monkeypatch):
    """`mwm eval nav` started as one of several processes (here by the environment) without
    --batch-size says so before anything loads: one plan call of every episode cannot be split."""
    for var, value in {"JAX_COORDINATOR_ADDRESS": "127.0.0.1:1", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "0"}.items():
        monkeypatch.setenv(var, value)
    (tmp_path / "m.safetensors").write_bytes(b"")  # never read
    assert main(["eval", "nav", "--model", str(tmp_path / "m.safetensors"), "--out", str(tmp_path / "nav")]) == 2
    assert "`mwm eval nav` over several processes needs --batch-size N" in capsys.readouterr().err
    assert not (tmp_path / "nav").exists()


# ------------------------------------------------------------------ the pieces, in one process
def test_each_process_builds_its_rows_of_the_batches_one_process_builds():
    """Two processes' iterators, each building its half of every batch, give the batches of one
    iterator; an iterator that skips a batch ends in the state of one that built it."""
    from mwmjax.data import BatchIterator, Stage1Samples
    from mwmjax.data.nwm_format import ArrayDataset
    from mwmjax.dataset_spec import load_dataset_spec
    from mwmjax.sim.synth import synth_arrays
    from mwmjax.sim.world import WorldConfig

    ds = ArrayDataset(*synth_arrays(0, 2, 24, image_size=16, world_config=WorldConfig(size=8)))
    builder = Stage1Samples(load_dataset_spec("sim"), context_size=2, goals_per_obs=2, min_goal_offset=-4,
                            max_goal_offset=4, len_traj_pred=4)
    one = BatchIterator(ds, builder, 4, seed=3, num_workers=0)
    halves = [BatchIterator(ds, builder, 4, seed=3, num_workers=0, rows=slice(2 * i, 2 * i + 2)) for i in range(2)]
    for _ in range(one.batches_per_epoch + 2):  # into the second epoch
        whole, parts = next(one), [next(h) for h in halves]
        for k in whole:
            assert np.array_equal(whole[k], np.concatenate([p[k] for p in parts])), k
    assert halves[0].state_dict() == one.state_dict()
    skipping = BatchIterator(ds, builder, 4, seed=3, num_workers=0)
    for _ in range(one.batches_per_epoch + 2):
        skipping.skip()
    assert skipping.state_dict() == one.state_dict()
    assert all(np.array_equal(a, b) for a, b in zip(next(skipping).values(), next(one).values()))
    with pytest.raises(MWMError, match="select none"):
        BatchIterator(ds, builder, 4, rows=slice(4, 6))


# ------------------------------------------------------------------ two processes on 127.0.0.1
HEARTBEAT = 10  # seconds: the bound a dead or hung process's peers stop within (plus polling)


def _ports():
    """Free ports on 127.0.0.1, each once: from a block of 500 of this xdist worker's own (gw0,
    gw1, ...), so the workers of one session never pick the same one, at a random place in it
    (sessions side by side rarely meet) and checked free."""
    import random

    worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw") or 0)
    lo = 20000 + 500 * (worker % 40)
    start = random.randrange(500)
    for k in range(500):
        port = lo + (start + k) % 500
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        yield port


PORTS = _ports()


def _env(devices: int) -> dict:
    """This test process's environment (its XLA flags and compile cache, tests/conftest.py)
    with `devices` host CPU devices, LLVM's optimisation level 0 and this checkout first on the
    path. (These processes compile a training step or an evaluation and run it once or twice:
    compiling is nearly all their time, and level 0 takes a quarter less of it than level 1.
    Every process compared compiles at the same level.)"""
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f
             and "xla_backend_optimization_level" not in f]
    flags += [f"--xla_force_host_platform_device_count={devices}", "--xla_backend_optimization_level=0"]
    return {**os.environ, "XLA_FLAGS": " ".join(flags),
            "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]), "PYTHONUNBUFFERED": "1"}


def _start(args, cwd, *, processes: int = 0, by: str = "flags", port: int | None = None):
    """`mwm ARGS` as one process with 2 host devices (processes=0) or as `processes` processes
    with 1 device each, joined on 127.0.0.1 by flags or by the environment; each process runs in
    cwd/p<i> (so a relative --out is a folder of its own: what process 1 writes shows)."""
    cmd = [sys.executable, "-m", "mwmjax.cli", *args]
    if not processes:
        (cwd / "one").mkdir(parents=True, exist_ok=True)
        return [subprocess.Popen(cmd, cwd=cwd / "one", env=_env(2), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True)]
    port = port or next(PORTS)
    procs = []
    for i in range(processes):
        env = _env(1) | {"JAX_COORDINATOR_BIND_ADDRESS": f"127.0.0.1:{port}"}  # loopback only
        extra = ["--heartbeat-timeout", str(HEARTBEAT)]
        if by == "flags":
            extra += ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(processes), "--process-id", str(i)]
        else:
            env |= {"JAX_COORDINATOR_ADDRESS": f"127.0.0.1:{port}", "JAX_NUM_PROCESSES": str(processes),
                    "JAX_PROCESS_ID": str(i)}
        (cwd / f"p{i}").mkdir(parents=True, exist_ok=True)
        procs.append(subprocess.Popen(cmd + extra, cwd=cwd / f"p{i}", env=env, stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True))
    return procs


def _wait(procs, timeout: float = 400):
    """[(exit status, stdout, stderr)] of every process; all are killed if one outlives `timeout`."""
    deadline, out = time.monotonic() + timeout, []
    try:
        for p in procs:
            o, e = p.communicate(timeout=max(1.0, deadline - time.monotonic()))
            out.append((p.returncode, o, e))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    return out


def _ok(results):
    for rc, _, err in results:
        assert rc == 0, err[-3000:]
    return [json.loads(out.strip().splitlines()[-1]) for _, out, _ in results]


def _files(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def _leaves(path):
    import jax

    from mwmjax.checkpoints import load_tree

    tree, meta = load_tree(path)
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)], meta


def _rows(run, drop=("steps_per_s", "compile_s")):
    from mwmjax.train.sinks import read_jsonl

    return [{k: v for k, v in r.items() if k not in drop} for r in read_jsonl(run / "metrics.jsonl") if "loss" in r]


def _same_file(a: Path, b: Path) -> None:
    """Equal bytes; for safetensors equal tensors and metadata (the header's order varies)."""
    if a.suffix != ".safetensors":
        assert a.read_bytes() == b.read_bytes(), a
        return
    from mwmjax.checkpoints.tensors import load_safetensors, read_safetensors_metadata

    ta, tb = load_safetensors(a), load_safetensors(b)
    assert sorted(ta) == sorted(tb) and read_safetensors_metadata(a) == read_safetensors_metadata(b), a
    _same_leaves([ta[k] for k in sorted(ta)], [tb[k] for k in sorted(tb)])


def _same_leaves(a, b):
    assert len(a) == len(b) and all(x.dtype == y.dtype and x.tobytes() == y.tobytes() for x, y in zip(a, b))


TRAIN = ["train", "stage1", "--config", str(TINY), "--out", "run", "--no-progress"]


def _train_two_and_one(tmp_path, steps: int, ref_steps: int):
    """Stage I for `steps` over 2 processes (joined by flags, each in its own folder with `--out
    run`) beside one process on 2 host devices for `ref_steps`; checks what both print and that
    process 1 wrote nothing. -> (process 0's run folder, the reference's, its final JSON)."""
    two = tmp_path / "two"
    results = _wait(_start([*TRAIN, "--steps", str(steps)], two, processes=2, by="flags")
                    + _start([*TRAIN, "--steps", str(ref_steps), "--set", "train.devices=2"], tmp_path))
    p0, p1, ref = _ok(results)
    assert (p0["process"], p1["process"], p0["step"]) == (0, 1, steps) and "process" not in ref
    assert p0["loss"] == p1["loss"]
    assert "[process 1/2] stage1: step compiled" in results[1][2]
    a, b = two / "p0" / "run", tmp_path / "one" / "run"
    assert not (two / "p1" / "run").exists()
    assert _files(a) == _files(b) == ["checkpoint.safetensors", "metrics.jsonl", "model.safetensors"]
    assert _rows(a) == _rows(b)[:steps] and len(_rows(a)) == steps  # each row once
    return a, b, ref


def _same_runs(a, b, steps):
    assert _rows(a) == _rows(b) and [r["step"] for r in _rows(a)] == list(range(1, steps + 1))
    (la, ma), (lb, mb) = _leaves(a / "checkpoint.safetensors"), _leaves(b / "checkpoint.safetensors")
    _same_leaves(la, lb)
    assert ma["iterator"] == mb["iterator"] and ma["step"] == mb["step"] == steps
    from mwmjax.model import load_model

    wa, wb = load_model(a / "model.safetensors")[0], load_model(b / "model.safetensors")[0]
    _same_leaves(_tree_leaves(wa.params), _tree_leaves(wb.params))


@pytest.mark.slow
def test_two_processes_train_as_one_process_on_two_devices(tmp_path):
    """Stage I, 2 steps over two processes of one CPU device each, launched by flags, against
    one process with 2 host devices: every loss, checkpoint leaf and model tensor is equal, and
    process 1 (in a folder of its own, `--out run`) writes nothing. (Exact: see the module doc.)"""
    a, b, _ = _train_two_and_one(tmp_path, 2, 2)
    _same_runs(a, b, 2)


@pytest.mark.long
@pytest.mark.parametrize("steps", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_two_processes_train_and_resume_as_one_process(tmp_path, steps):
    """`steps` steps over two processes launched by flags, then resumed to 2·steps by two
    processes launched by the environment, equal one process on 2 host devices training 2·steps
    straight: every loss (each row written once), checkpoint leaf and model tensor, byte for byte;
    process 1 writes nothing. For the resume, process 1 holds a copy of the checkpoint to read (as
    a host without a shared folder would) and leaves it as it was. (Exact: see the module doc.)"""
    a, b, ref = _train_two_and_one(tmp_path, steps, 2 * steps)
    two = tmp_path / "two"
    shutil.copytree(a, two / "p1" / "run")
    copy = (two / "p1" / "run" / "checkpoint.safetensors").read_bytes()
    p0, p1 = _ok(_wait(_start([*TRAIN, "--steps", str(2 * steps), "--resume"], two, processes=2, by="environment")))
    assert p0["loss"] == p1["loss"] == ref["loss"] and p0["step"] == 2 * steps
    assert (two / "p1" / "run" / "checkpoint.safetensors").read_bytes() == copy
    _same_runs(a, b, 2 * steps)


def _tree_leaves(tree):
    import jax

    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def _watch(procs):
    """Every line each process prints (stdout and stderr), as it prints it: [[its lines] per
    process], filled by threads reading the pipes (instead of `communicate`)."""
    import threading

    lines = [[] for _ in procs]
    for p, into in zip(procs, lines):
        for pipe in (p.stdout, p.stderr):
            threading.Thread(target=lambda f=pipe, to=into: to.extend(f), daemon=True).start()
    return lines


@pytest.fixture(scope="module")
def eval_files(tmp_path_factory):
    """A folder with a tiny synthesised dataset (data/) and the tiny model (m.safetensors) of
    tests/models.py, for the evaluations of several processes."""
    from data_tools.synth import synthesize
    from mwmjax.model import save_model
    from mwmjax.sim.world import WorldConfig

    from models import tiny_model

    root = tmp_path_factory.mktemp("eval")
    synthesize(root / "data", seed=1, num_traj=3, traj_len=20, image_size=32, world_config=WorldConfig(size=12))
    save_model(root / "m.safetensors", tiny_model())
    return root


def _eval_in(tmp_path, eval_files):
    """tmp_path with the evaluation files linked in (a process in tmp_path/p<i> reads ../data)."""
    for name in ("data", "m.safetensors"):
        (tmp_path / name).symlink_to(eval_files / name)
    return tmp_path


def _rank_args(samples: int = 3):
    return ["eval", "rank", "--model", "../m.safetensors", "--data", "../data", "--split", "train",
            "--lpips-weights", "random", "--num-candidates", "3", "--len-traj", "2", "--sampler", "ddim2",
            "--batch-size", "1", "--max-samples", str(samples), "--out", "out"]


@pytest.mark.long
@pytest.mark.parametrize("how, program", [
    (signal.SIGKILL, "train"), (signal.SIGSTOP, "eval"), pytest.param(signal.SIGSTOP, "train", marks=pytest.mark.slow)],
    ids=["killed", "hung", "hung-training"])
def test_a_dead_or_hung_process_ends_the_run_within_the_heartbeat_bound(tmp_path, eval_files, how, program):
    """Process 1 killed (or stopped: alive, silent) while both run: process 0 exits non-zero
    within the heartbeat timeout and a margin for a loaded machine, saying why, instead of
    waiting for its peer forever. Training: process 1 is stopped once both are past their first
    step. An evaluation (`mwm eval rank`, far quicker to compile): once process 0 has evaluated
    a batch, so both have joined; process 0 then waits for process 1's samples (a collective)
    until the heartbeat timeout ends it: the bound does not depend on what the processes run."""
    if program == "train":
        procs = _start([*TRAIN, "--steps", "100000"], tmp_path, processes=2, by="environment")
        metrics = tmp_path / "p0" / "run" / "metrics.jsonl"
        started = lambda: metrics.exists() and '"loss"' in metrics.read_text()  # noqa: E731
    else:
        procs = _start(_rank_args(samples=40), _eval_in(tmp_path, eval_files), processes=2, by="flags")
        started = lambda: any("rank eval: batch" in line for line in lines[0])  # noqa: E731
    lines = _watch(procs)
    try:
        deadline = time.monotonic() + 400
        while not started():
            assert time.monotonic() < deadline and all(p.poll() is None for p in procs), lines
            time.sleep(0.2)
        os.kill(procs[1].pid, how)
        t0 = time.monotonic()
        try:
            procs[0].wait(timeout=HEARTBEAT + 20)
        except subprocess.TimeoutExpired:
            pytest.fail(f"process 0 still runs {HEARTBEAT + 20} s after process 1 was {how.name}ed")
        elapsed = time.monotonic() - t0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()
    time.sleep(0.5)  # the reading threads take the last lines
    err = "".join(lines[0])
    assert procs[0].returncode != 0 and elapsed < HEARTBEAT + 20
    assert ("mwm: [process 0/2] error: the run stopped" in err  # a collective broke: our message
            or "Terminating process because the JAX distributed service detected fatal errors" in err), err[-3000:]


def _rollout_args():
    return ["eval", "rollout", "--model", "../m.safetensors", "--data", "../data", "--split", "train", "--samplers",
            "ddim2", "--modes", "time,rollout", "--rollout-fps", "4", "--horizons", "1,2", "--num-future", "8",
            "--batch-size", "2", "--max-samples", "5", "--lpips-weights", "random", "--out", "out"]


def _evaluate_two_and_one(tmp_path, args, name):
    """`mwm ARGS` over 2 processes (by flags) beside one process; checks that process 1 wrote
    nothing and both wrote the same files. -> (process 0's out folder, the reference's)."""
    results = _wait(_start(args, tmp_path, processes=2, by="flags") + _start(args, tmp_path), timeout=300)
    for rc, _, err in results:
        assert rc == 0, err[-3000:]
    assert f"process 0 wrote out/{name}.json" in results[1][1] and not (tmp_path / "p1" / "out").exists()
    two, one = tmp_path / "p0" / "out", tmp_path / "one" / "out"
    assert _files(two) == _files(one)
    for f in _files(one):
        if f.endswith(".png"):
            _same_file(two / f, one / f)
    return two, one


def test_two_processes_evaluate_the_samples_as_one_process(tmp_path, eval_files):
    """`mwm eval rollout` over 2 processes: 3 batches split 1 + 2, the per-sample results
    gathered in order; the report (timings apart) and the figures are those of one process,
    and process 1 writes nothing."""
    two, one = _evaluate_two_and_one(_eval_in(tmp_path, eval_files), _rollout_args(), "rollout")

    def untimed(path):
        res = json.loads(path.read_text())
        for r in res["runs"].values():
            for k in ("ms_per_rollout", "ms_per_rollout_ci95", "ms_per_rollout_calls", "compile_s"):
                r.pop(k, None)  # the baselines are not timed
        return res

    a, b = untimed(two / "rollout.json"), untimed(one / "rollout.json")
    assert a == b and a["runs"]["DDIM 2 time"]["horizons"]["2s"]["lpips"]["n"] == 5


def test_two_processes_rank_the_samples_as_one_process(tmp_path, eval_files):
    """`mwm eval rank` over 2 processes: 3 batches of one sample split 1 + 2 (each sample ranked
    with its own keys); the report (timings apart) is one process's, process 1 writes nothing."""
    two, one = _evaluate_two_and_one(_eval_in(tmp_path, eval_files), _rank_args(), "rank")
    a, b = (json.loads((d / "rank.json").read_text()) for d in (two, one))
    assert a.pop("timing")["episodes_per_call"] == b.pop("timing")["episodes_per_call"] == 1
    assert a == b and len(a["per_episode"]["hit"]) == 3


def test_two_processes_navigate_as_one_process(tmp_path, eval_files):
    """`mwm eval nav --batch-size 2` over 2 processes: 4 episodes in 2 batches, one each (open
    and closed loop, the third episode's figures drawn by process 1): nav.json (timings apart)
    and the figures are one process's with the same batch size, and process 1 writes nothing."""
    args = ["eval", "nav", "--model", "../m.safetensors", "--world-seed", "0", "--world-size", "12", "--episodes", "4",
            "--batch-size", "2", "--replan-every", "2", "--min-goal-distance", "0.7", "--figures", "3",
            "--lpips-weights", "random",
            "--num-samples", "4", "--topk", "2", "--iterations", "1", "--len-traj", "3", "--sampler", "ddim2",
            "--out", "out"]
    two, one = _evaluate_two_and_one(_eval_in(tmp_path, eval_files), args, "nav")

    def untimed(path):
        res = json.loads(path.read_text())
        res.pop("compile_s")
        for m in res["modes"].values():
            m.pop("ms_per_plan_call"), m.pop("ms_per_episode_plan")
        return res

    a, b = untimed(two / "nav.json"), untimed(one / "nav.json")
    assert a == b and a["episodes_per_call"] == 2 and len(a["modes"]["closed"]["ne_per_episode"]) == 4
    assert "nav_candidates_2.png" in a["figures"]


@pytest.mark.long
@pytest.mark.parametrize("steps", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_a_two_process_sweep_is_the_one_process_sweep(tmp_path, steps):
    """`mwm sweep` of 2 runs over 2 processes: the ("runs", "data") mesh spans them (run 0 on
    process 0, run 1 on process 1, each process building only its run's batches), and the group
    checkpoint, every run's metrics, sample grids and model, and the table equal one process's
    on 2 host devices; process 1 writes nothing."""
    args = ["sweep", "stage1", "--config", str(TINY), "--grid", "train.lr=3e-4,1e-3", "--steps", str(steps),
            "--out", "sw", "--no-progress", "--set", f"log.sample_every={steps}"]
    p0, p1, ref = _ok(_wait(_start(args, tmp_path, processes=2, by="flags") + _start([*args, "--devices", "2"], tmp_path)))
    assert p0["runs"] == p1["runs"] == ref["runs"] == 2 and p0["compiles"] == 1
    two, one = tmp_path / "p0" / "sw", tmp_path / "one" / "sw"
    assert not (tmp_path / "p1" / "sw").exists() and _files(two) == _files(one)
    assert any(f.endswith(".png") for f in _files(one))
    (la, ma), (lb, mb) = _leaves(two / "groups" / "0" / "checkpoint.safetensors"), \
        _leaves(one / "groups" / "0" / "checkpoint.safetensors")
    _same_leaves(la, lb)
    assert ma["iterator"] == mb["iterator"]
    for f in _files(one):
        if f.endswith((".png", "model.safetensors")):
            _same_file(two / f, one / f)
        if f.endswith("metrics.jsonl"):
            assert _rows((two / f).parent) == _rows((one / f).parent)
    table = lambda d: json.loads((d / "sweep.json").read_text())["table"]  # noqa: E731
    assert table(two) == table(one)


def _base_model(path: Path) -> Path:
    """An untrained model of tiny_stage1.yaml's architecture at `path` (random N(0, 0.05²)
    parameters from numpy: nothing to compile), for ACC to post-train."""
    import jax
    import jax.numpy as jnp

    from mwmjax import cdit
    from mwmjax.model import WorldModel, save_model
    from mwmjax.tokenizer import resolve_tokenizer
    from mwmjax.train.config import load_config

    cfg = load_config(TINY)
    rng = np.random.default_rng(0)
    shapes = jax.eval_shape(lambda: cdit.init(jax.random.PRNGKey(0), cfg.model))
    params = jax.tree_util.tree_map(lambda s: jnp.asarray(rng.normal(0, 0.05, s.shape), jnp.float32), shapes)
    save_model(path, WorldModel(params, cfg.model, *resolve_tokenizer(cfg.tokenizer), cfg.data.dataset))
    return path


@pytest.mark.long
@pytest.mark.parametrize("steps", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_two_processes_post_train_acc_as_one_process(tmp_path, steps):
    """An ACC run (LoRA adapters on a frozen Stage I model, sample grids on) over 2 processes
    launched by the environment equals one process on 2 host devices, adapters and grids byte
    for byte; process 1 writes nothing."""
    import yaml

    cfg = yaml.safe_load(TINY.read_text()) | {"stage": "acc", "init": {"world_model": str(_base_model(
        tmp_path / "base.safetensors"))}}
    cfg["data"] |= {"num_future": 3, "window": 4}
    cfg["acc"] = {"batch_size": 2, "loss": "l2", "lora": {"r": 4}}
    cfg["log"] |= {"sample_every": steps}
    (tmp_path / "acc.yaml").write_text(yaml.safe_dump(cfg))
    args = ["train", "acc", "--config", str(tmp_path / "acc.yaml"), "--out", "run", "--no-progress", "--steps", str(steps)]
    p0, _, ref = _ok(_wait(_start(args, tmp_path, processes=2, by="environment")
                           + _start([*args, "--set", "acc.devices=2"], tmp_path)))
    assert p0["loss"] == ref["loss"] and p0["step"] == steps
    two, one = tmp_path / "p0" / "run", tmp_path / "one" / "run"
    assert not (tmp_path / "p1" / "run").exists() and _files(two) == _files(one)
    assert any(f.startswith("samples/") for f in _files(one))
    _same_leaves(_leaves(two / "checkpoint.safetensors")[0], _leaves(one / "checkpoint.safetensors")[0])
    for f in _files(one):
        if f.startswith(("adapter/", "samples/")):  # (model.safetensors records the config: devices differ)
            _same_file(two / f, one / f)
