"""What a file may make a reader do: pickled globals outside the allow-list warn or are refused
(never run), and checksums catch damage the formats themselves would not."""

import json
import os
import pickle
import shutil
import struct
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

from mwmjax import checkpoints
from mwmjax.checkpoints import load_nwm, load_torch, peft, save_torch_like, torch_save
from mwmjax.checkpoints.tensors import CHECKSUM_KEY, checksum, load_safetensors, load_tree, save_tree
from mwmjax.errors import MWMError
from mwmjax.files import atomic_write
from mwmjax.model import load_model

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "mwmjax" / "assets" / "demo" / "stage1.safetensors"


class _Evil:
    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _globals_pickle(entries: dict[str, tuple[str, str]]) -> bytes:
    """A protocol-2 pickle of {key: module.name()} built opcode by opcode, so the globals need
    not exist here (torch.optim is not installed)."""
    out = b"\x80\x02}("
    for key, (module, name) in entries.items():
        k = key.encode()
        out += b"X" + struct.pack("<I", len(k)) + k + b"c" + module.encode() + b"\n" + name.encode() + b"\n)\x81"
    return out + b"u."


def _zip_with_pickle(path: Path, pkl: bytes) -> Path:
    with atomic_write(path) as tmp:
        torch_save._write_zip(tmp, path.stem, pkl, [], "little")
    return path


# ---------------------------------------------------------------------------- pickled globals
@pytest.mark.parametrize("legacy", [False, True])
def test_refused_globals_warn_once_and_strict_refuses(tmp_path, legacy):
    marker = tmp_path / "pwned"
    p = tmp_path / "evil.pth"
    save_torch_like(p, {"w": np.ones(3, np.float32), "system": _Evil(os.system, f"touch {marker}"),
                        "again": _Evil(os.system, f"touch {marker}"), "eval": _Evil(eval, "1")}, legacy=legacy)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = load_torch(p)
    assert len(caught) == 1 and caught[0].category is UserWarning  # one warning per file, each global named once
    msg = str(caught[0].message)
    assert str(p) in msg and msg.count("posix.system") + msg.count("nt.system") == 1 and "builtins.eval" in msg
    assert "strict=True" in msg
    np.testing.assert_array_equal(out["w"], np.ones(3, np.float32))
    with pytest.raises(MWMError, match=r"refused.*(posix|nt)\.system, builtins\.eval.*strict=False"):
        load_torch(p, strict=True)
    assert not marker.exists()


def test_benign_globals_stay_silent_even_when_strict(tmp_path, fixtures):
    p = _zip_with_pickle(tmp_path / "benign.pth", _globals_pickle({
        "args": ("argparse", "Namespace"), "opt": ("torch.optim.adamw", "AdamW"), "sched": ("torch.optim.lr_scheduler", "StepLR"),
        "device": ("torch", "device"), "od": ("collections", "OrderedDict")}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = load_torch(p, strict=True)
        load_torch(fixtures / "cdit_nwm.pth.tar", strict=True)  # NWM's checkpoint: argparse.Namespace + tensors
        load_torch(fixtures / "lpips_alex_lin_v0.1.pth", strict=True)
    assert out["opt"].target == "torch.optim.adamw.AdamW" and out["args"].target == "argparse.Namespace"
    assert dict(out["od"]) == {}
    # a model class or any other module is not on the list
    q = _zip_with_pickle(tmp_path / "model.pth", _globals_pickle({"m": ("models", "CDiT"), "o": ("torch.optimx", "A")}))
    with pytest.warns(UserWarning, match=r"models\.CDiT, torch\.optimx\.A"):
        load_torch(q)


def test_weights_loaders_are_strict_by_default(tmp_path, fixtures):
    """load_nwm (the CLI's `init.nwm`) refuses a checkpoint whose pickle would run a command;
    strict=False loads it with a warning, and the command never runs."""
    marker = tmp_path / "pwned"
    ckpt = load_torch(fixtures / "cdit_nwm.pth.tar", select=lambda k: k in ("ema", "epoch"))
    p = tmp_path / "evil.pth.tar"
    save_torch_like(p, {**ckpt, "args": _Evil(os.system, f"touch {marker}")})
    with pytest.raises(MWMError, match=r"evil\.pth\.tar: refused.*(posix|nt)\.system"):
        load_nwm(p, num_heads=4)
    with pytest.warns(UserWarning, match=r"(posix|nt)\.system"):
        params, _ = load_nwm(p, num_heads=4, strict=False)
    assert params["pos_embed"].shape == ckpt["ema"]["pos_embed"].shape and not marker.exists()


def test_trajectory_pickle_cannot_run_code(tmp_path):
    from mwmjax.data.nwm_format import NWMFolderDataset
    from mwmjax.data.transforms import encode_image

    marker = tmp_path / "pwned"
    root = tmp_path / "data"
    for name in ("good", "evil"):
        (root / name).mkdir(parents=True)
        for i in range(4):
            (root / name / f"{i}.jpg").write_bytes(encode_image(np.full((8, 8, 3), 100 + i, np.uint8), ".jpg"))
        data = {"position": np.zeros((4, 2)), "yaw": np.zeros(4)}
        if name == "evil":
            data["hook"] = _Evil(os.system, f"touch {marker}")
        (root / name / "traj_data.pkl").write_bytes(pickle.dumps(data))
    with pytest.raises(MWMError, match=r"evil/traj_data\.pkl.*refusing to unpickle (posix|nt)\.system"):
        NWMFolderDataset(root, None, "sim", 8)
    ds = NWMFolderDataset(root, None, "sim", 8, on_bad="skip")
    assert ds.num_trajectories == 1 and "evil" in ds.skipped[0] and not marker.exists()
    (root / "train").mkdir()
    for bad in ("../outside", "/etc", "a\x00b"):
        (root / "train" / "traj_names.txt").write_text(f"good\n{bad}\n")
        with pytest.raises(MWMError, match="is not a folder below the data folder"):
            NWMFolderDataset(root, "train", "sim", 8)


def test_a_broadcast_view_is_bounded(tmp_path):
    """A stride-0 view may hold more elements than its storage (torch's expand), but not without bound."""
    from mwmjax.checkpoints import StorageView

    p = tmp_path / "expand.pth"
    save_torch_like(p, {"x": StorageView(np.full(1, 2.0, np.float32), 0, (4, 3), (0, 0))})
    assert load_torch(p)["x"].tolist() == [[2.0] * 3] * 4
    save_torch_like(p, {"x": StorageView(np.ones(1, np.float32), 0, (1 << 20, 1 << 20), (0, 0))})
    with pytest.raises(MWMError, match=r"expand\.pth: damaged file \(a tensor of shape \(1048576, 1048576\) expands"):
        load_torch(p)


def test_cycles_and_deep_nesting_are_refused(tmp_path):
    loop = [np.zeros(2, np.float32)]
    loop.append(loop)
    p = tmp_path / "cycle.pth"
    save_torch_like(p, {"a": loop})
    back = load_torch(p)  # a cycle is a valid pickle ...
    assert back["a"][1] is back["a"]
    with pytest.raises(MWMError, match="'a.1' contains itself"):  # ... but not a state dict
        checkpoints.flatten_state_dict(back)
    deep = _zip_with_pickle(tmp_path / "deep.pth", b"\x80\x02" + b"]" * 100_000 + b"a" * 99_999 + b".")
    with pytest.raises(MWMError, match=r"deep\.pth: damaged file \(its pickled object is nested too deeply"):
        load_torch(deep)


def test_a_damaged_memo_index_is_refused_before_unpickling(tmp_path):
    """CPython's unpickler would size its memo table by this index (2**40 entries: terabytes)."""
    bomb = b"\x80\x02}p1099511627776\n."  # PUT 2**40 right after the first object
    p = _zip_with_pickle(tmp_path / "memo.pth", bomb)
    with pytest.raises(MWMError, match=r"memo\.pth: damaged file \(its data\.pkl pickle names memo entry 1099511627776"):
        load_torch(p)
    q = tmp_path / "memo.ckpt"
    q.write_bytes(bomb)
    with pytest.raises(MWMError, match=r"memo\.ckpt: damaged file \(its numpy pickle names memo entry"):
        checkpoints.load_numpy_pickle(q)
    q.write_bytes(pickle.dumps([np.full(1, i) for i in range(300)], protocol=2))  # LONG_BINPUT past entry 255
    assert b"r\x00\x01\x00\x00" in q.read_bytes() and checkpoints.load_numpy_pickle(q)[299][0] == 299


# ---------------------------------------------------------------------------- checksums
def _flip(path: Path, at: int, bit: int = 0) -> None:
    raw = bytearray(path.read_bytes())
    raw[at] ^= 1 << bit
    path.write_bytes(bytes(raw))


def _data_start(path: Path) -> int:
    (n,) = struct.unpack("<Q", path.read_bytes()[:8])
    return 8 + n


def test_a_bit_flip_in_the_shipped_model_is_caught(tmp_path):
    wm, _ = load_model(SHIPPED)
    p = tmp_path / "stage1.safetensors"
    shutil.copyfile(SHIPPED, p)
    at = (_data_start(p) + p.stat().st_size) // 2
    _flip(p, at, 3)
    with pytest.raises(MWMError, match=r"stage1\.safetensors: damaged file .*CRC-32.*verify=False"):
        load_model(p)
    damaged, _ = load_model(p, verify=False)  # the opt-out reads it, one value different
    import jax

    diff = [int(np.sum(np.asarray(a) != np.asarray(b))) for a, b in
            zip(jax.tree_util.tree_leaves(wm.params), jax.tree_util.tree_leaves(damaged.params))]
    assert sum(diff) == 1
    # a digit of the config in the JSON header: well-formed, but not what was written
    shutil.copyfile(SHIPPED, p)
    raw = p.read_bytes()
    at = raw.index(b'\\"depth\\": 4') + len(b'\\"depth\\": ')
    p.write_bytes(raw[:at] + b"5" + raw[at + 1:])
    with pytest.raises(MWMError, match="CRC-32"):
        load_model(p)


def test_files_without_a_checksum_load_silently(tmp_path):
    """Files written before the checksum (or by other tools) load, with no warning."""
    import safetensors.numpy

    p = tmp_path / "t.safetensors"
    save_tree(p, {"w": np.arange(6, dtype=np.float32)}, metadata={"step": 2})
    meta = checkpoints.read_safetensors_metadata(p)
    assert CHECKSUM_KEY not in meta and CHECKSUM_KEY in json.loads(p.read_bytes()[8:_data_start(p)])["__metadata__"]
    old = tmp_path / "old.safetensors"
    safetensors.numpy.save_file(load_safetensors(p), str(old), metadata=meta)  # the same file, no checksum
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tree, md = load_tree(old)
    assert md == {"step": 2} and tree["w"].tolist() == [0, 1, 2, 3, 4, 5]
    _flip(old, _data_start(old) + 4)
    assert load_tree(old)[0]["w"][1] != 1  # nothing to check it against: read as it is


def test_checksum_covers_names_dtypes_shapes_and_metadata():
    a = np.arange(12, dtype=np.int32)
    base = checksum({"a": a, "b": np.ones(2)}, {"format": "x"})
    assert base == checksum({"b": np.ones(2), "a": a.copy()}, {"format": "x"})  # order and identity do not matter
    assert base == checksum({"a": a, "b": np.ones(2)}, {"format": "x", CHECKSUM_KEY: "anything"})
    others = [checksum({"a": a.view(np.float32), "b": np.ones(2)}, {"format": "x"}),  # same bytes, other dtype
              checksum({"a": a.reshape(3, 4), "b": np.ones(2)}, {"format": "x"}),  # same bytes, other shape
              checksum({"c": a, "b": np.ones(2)}, {"format": "x"}),  # other name
              checksum({"a": a, "b": np.ones(2)}, {"format": "y"}),  # other metadata
              checksum({"a": a, "b": np.ones(2)}, {}),
              checksum({"a": a.astype(">i4"), "b": np.ones(2)}, {"format": "x"})]  # big-endian: same values
    assert len(set(others[:-1])) == 5 and base not in others[:-1] and others[-1] == base


def test_zip_records_are_checked_against_their_crc(tmp_path, fixtures):
    p = tmp_path / "cdit.pth.tar"
    shutil.copyfile(fixtures / "cdit_nwm.pth.tar", p)
    info = next(i for i in zipfile.ZipFile(p).infolist() if i.filename.endswith("/data/0"))
    (name_len, extra_len) = struct.unpack_from("<26xHH", p.read_bytes(), info.header_offset)
    _flip(p, info.header_offset + 30 + name_len + extra_len + 5)
    with pytest.raises(MWMError, match=r"cdit\.pth\.tar: damaged file \(record '.*/data/0' fails its CRC-32"):
        load_torch(p)
    intact = load_torch(fixtures / "cdit_nwm.pth.tar")
    loose = load_torch(p, verify=False)
    flat_a, flat_b = checkpoints.flatten_state_dict(intact), checkpoints.flatten_state_dict(loose)
    assert sum(int(np.sum(flat_a[k].view(np.uint32) != flat_b[k].view(np.uint32))) for k in flat_a) == 1


def test_peft_adapter_shapes_are_checked(tmp_path, fixtures):
    base, _ = load_nwm(fixtures / "cdit_nwm.pth.tar", num_heads=4)
    d = tmp_path / "adapter"
    shutil.copytree(fixtures / "lora_adapter", d)
    cfg = json.loads((d / "adapter_config.json").read_text())
    (d / "adapter_config.json").write_text(json.dumps({**cfg, "r": 4}))
    with pytest.raises(MWMError, match=r"adapter for blocks\.0\.adaLN_modulation\.1 has A \(8, 96\).*rank 4"):
        peft.load_peft(d, base)
    for bad in ({**cfg, "r": 0}, {**cfg, "target_modules": [3]}, {**cfg, "lora_dropout": 1.5}, [cfg]):
        (d / "adapter_config.json").write_text(json.dumps(bad))
        with pytest.raises(MWMError, match=r"adapter_config\.json: damaged file"):
            peft.load_peft(d, base)
