"""LoRA on the CDiT's adaLN modulations: peft parity (lora_io.npz), merge, init, save/load."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mwmjax import cdit, lora
from mwmjax.checkpoints import peft
from mwmjax.checkpoints.nwm import load_nwm
from mwmjax.errors import MWMError


def nhwc(a):
    return np.moveaxis(a, -3, -1)


@pytest.fixture(scope="module")
def base(fixtures):
    return load_nwm(fixtures / "cdit_nwm.pth.tar", num_heads=4)


@pytest.fixture(scope="module")
def io(fixtures):
    io = np.load(fixtures / "cdit_io.npz")
    return (nhwc(io["x"]), io["t"], io["y"], nhwc(io["x_cond"]), io["rel_t"])


def test_peft_adapter_reproduces_lora_io(base, io, fixtures):
    params, cfg = base
    adapters, lcfg = peft.load_peft(fixtures / "lora_adapter", params)
    assert (lcfg.r, lcfg.alpha, lcfg.dropout, lcfg.target_modules) == (8, 16.0, 0.1, ("adaLN_modulation.1",))
    assert sorted(adapters) == ["blocks.adaLN_modulation", "final_layer.adaLN_modulation"]
    want = nhwc(np.load(fixtures / "lora_io.npz")["out"])
    out = cdit.apply(lora.inject(params, adapters, lcfg), cfg, *io)
    np.testing.assert_allclose(np.asarray(out), want, rtol=1e-4, atol=1e-5)
    merged = cdit.apply(lora.merge(params, adapters, lcfg), cfg, *io)
    np.testing.assert_allclose(np.asarray(merged), want, rtol=1e-4, atol=1e-5)
    # the adapter really changes the output (the fixture's lora_B is non-zero)
    assert np.abs(np.asarray(cdit.apply(params, cfg, *io)) - want).max() > 1e-3


def test_save_load_round_trip(base, fixtures, tmp_path):
    params, _ = base
    adapters, lcfg = peft.load_peft(fixtures / "lora_adapter", params)
    peft.save_peft(tmp_path / "adapter", adapters, lcfg, params)
    back, lcfg2 = peft.load_peft(tmp_path / "adapter", params)
    assert lcfg2 == lcfg
    for k in adapters:
        np.testing.assert_array_equal(np.asarray(back[k]["A"]), np.asarray(adapters[k]["A"]))
        np.testing.assert_array_equal(np.asarray(back[k]["B"]), np.asarray(adapters[k]["B"]))
    from safetensors.numpy import load_file

    ours = load_file(str(tmp_path / "adapter" / "adapter_model.safetensors"))
    theirs = load_file(str(fixtures / "lora_adapter" / "adapter_model.safetensors"))
    assert sorted(ours) == sorted(theirs)
    assert all(ours[k].shape == theirs[k].shape for k in ours)


def test_init_is_peft_like_and_identity(base, io):
    params, cfg = base
    lcfg = lora.LoRAConfig(r=4, alpha=8)
    adapters = lora.init(jax.random.PRNGKey(0), params, lcfg)
    a = adapters["blocks.adaLN_modulation"]
    assert a["A"].shape == (cfg.depth, cfg.hidden_size, 4) and a["B"].shape == (cfg.depth, 4, 11 * cfg.hidden_size)
    assert float(jnp.abs(a["A"]).max()) <= 1 / np.sqrt(cfg.hidden_size) and float(jnp.abs(a["B"]).max()) == 0
    np.testing.assert_array_equal(cdit.apply(lora.inject(params, adapters, lcfg), cfg, *io), cdit.apply(params, cfg, *io))


def test_dropout_only_with_key(base, io, fixtures):
    params, cfg = base
    adapters, lcfg = peft.load_peft(fixtures / "lora_adapter", params)
    det = cdit.apply(lora.inject(params, adapters, lcfg), cfg, *io)
    d1 = cdit.apply(lora.inject(params, adapters, lcfg, jax.random.PRNGKey(1)), cfg, *io)
    d1b = cdit.apply(lora.inject(params, adapters, lcfg, jax.random.PRNGKey(1)), cfg, *io)
    d2 = cdit.apply(lora.inject(params, adapters, lcfg, jax.random.PRNGKey(2)), cfg, *io)
    np.testing.assert_array_equal(d1, d1b)
    assert not np.allclose(d1, det) and not np.allclose(d1, d2)


def test_bad_targets_and_folder(base, tmp_path):
    params, _ = base
    with pytest.raises(MWMError, match="match no Linear"):
        lora.init(jax.random.PRNGKey(0), params, lora.LoRAConfig(target_modules=("nonexistent",)))
    with pytest.raises(MWMError, match="adapter_config.json"):
        peft.load_peft(tmp_path, params)
