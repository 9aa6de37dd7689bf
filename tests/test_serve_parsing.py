"""The service's request parsing on its own (no model, nothing compiled): bodies, fields, images
and the validated request each endpoint computes with. test_serve.py drives the same code over
HTTP; this file is what the mutation run of the parsing code uses (it takes about a second)."""

from __future__ import annotations

import base64
import json

import cv2
import numpy as np
import pytest

from mwmjax.serve.config import ServeConfig
from mwmjax.serve.parsing import (
    RequestError,
    RequestParser,
    _image_bytes,
    _int,
    _json_field,
    _vec3,
    decode_image,
    parse_body,
)

HW = (32, 32)


def png(seed: int, size=HW) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, size + (3,), dtype=np.uint8)
    return cv2.imencode(".png", img)[1].tobytes()


def unit_rgb(data: bytes) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return ((bgr[..., ::-1].astype(np.float32) / np.float32(255)) - np.float32(0.5)) / np.float32(0.5)


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def multipart(parts: list[tuple[str | None, bytes]]) -> tuple[str, bytes]:
    out = b""
    for name, value in parts:
        disp = "form-data" + (f'; name="{name}"' if name else "")
        out += f"--XyZ\r\nContent-Disposition: {disp}\r\n\r\n".encode() + value + b"\r\n"
    return "multipart/form-data; boundary=XyZ", out + b"--XyZ--\r\n"


def status(fn, *a) -> tuple[int, str]:
    with pytest.raises(RequestError) as e:
        fn(*a)
    return e.value.status, str(e.value)


# ---------------------------------------------------------------------------- bodies
def test_json_bodies():
    assert parse_body("application/json", b'{"a": [1, 2]}') == {"a": [1, 2]}
    assert parse_body("application/json; charset=utf-8", b'{"a": 1}') == {"a": 1}
    assert parse_body("", b'{"a": 1}') == {"a": 1}  # no Content-Type: JSON
    assert parse_body("Application/JSON", b"{}") == {}
    code, msg = status(parse_body, "application/json", b"{nope")
    assert code == 400 and "not valid JSON" in msg
    assert status(parse_body, "application/json", b"\xff\xfe")[0] == 400
    assert status(parse_body, "application/json", b"[1]") == (400, "the JSON body must be an object")
    code, msg = status(parse_body, "text/plain", b"hi")
    assert code == 415 and "'text/plain'" in msg


def test_multipart_bodies():
    ctype, body = multipart([("context", b"A"), ("context", b"B"), ("context", b"C"), ("goal", b"G"), (None, b"x"),
                             ("seed", b"7")])
    fields = parse_body(ctype, body)
    assert fields == {"context": [b"A", b"B", b"C"], "goal": b"G", "seed": b"7"}  # order kept, nameless part dropped
    ctype, body = multipart([("context", b"only")])
    assert parse_body(ctype, body) == {"context": b"only"}
    assert status(parse_body, "multipart/form-data", b"no boundary here") == (
        400, "malformed multipart/form-data body (check the boundary)")
    ctype, body = multipart([("context", b"A"), ("note", b"")])
    assert parse_body(ctype, body) == {"context": b"A", "note": b""}  # an empty part is empty bytes


# ---------------------------------------------------------------------------- fields
def test_json_fields_from_multipart_bytes_or_json_values():
    assert _json_field({"mu": b"[0.1, 0, 0]"}, "mu") == [0.1, 0, 0]
    assert _json_field({"mu": [0.1, 0, 0]}, "mu") == [0.1, 0, 0]
    assert _json_field({"seed": bytearray(b"3")}, "seed") == 3
    assert _json_field({}, "mu") is None and _json_field({}, "rel_t", 0.5) == 0.5
    code, msg = status(_json_field, {"mu": b"[0.1,"}, "mu")
    assert code == 400 and "'mu' must be JSON" in msg


def test_integers_and_vectors():
    assert _int(None, "seed", 4) == 4 and _int(3, "seed", 0) == 3 and _int(3.0, "seed", 0) == 3
    for bad in (1.5, True, "3", [3], float("inf"), float("-inf"), float("nan")):  # json.loads reads Infinity, NaN
        assert status(_int, bad, "seed", 0) == (400, f"seed must be an integer, got {bad!r}")
    assert _int(2**32 - 1, "seed", 0, (0, 2**32)) == 2**32 - 1 and _int(0, "seed", 0, (0, 2**32)) == 0
    for out_of_range in (2**32, 2**63, -1, 1e300):
        assert status(_int, out_of_range, "seed", 0, (0, 2**32)) == (
            400, f"seed must lie in [0, {2**32}), got {int(out_of_range)}")


def test_a_request_seed_outside_the_key_range_is_refused_before_it_reaches_a_batch():
    """PRNGKey folds seeds of 2**32 and more onto smaller ones and overflows at 2**63, in the
    worker that plans a whole batch of requests: the parser refuses them with a 400 instead."""
    ctx = [b64(png(i)) for i in range(4)]
    for seed in (2**32, 2**63, -3, float("inf")):
        for parse in (PARSER.plan, PARSER.rollout):
            body = {"context": ctx, "goal": b64(png(9)), "seed": seed, "actions": [[0.1, 0.0, 0.0]]}
            code, msg = status(parse, body)
            assert code == 400 and msg.startswith("seed must"), (parse, seed, msg)
    assert _vec3(None, "mu") is None
    np.testing.assert_array_equal(_vec3([1, 2, 3], "mu"), np.float32([1, 2, 3]))
    assert _vec3((0.5, 0, -1), "mu").dtype == np.float32
    for bad in ([1, 2], [1, 2, 3, 4], [1, float("nan"), 0], [1, float("inf"), 0], ["a", 0, 0], [[1, 2, 3]], 3):
        code, msg = status(_vec3, bad, "scale")
        assert code == 400 and "scale must be a list of 3" in msg, bad


def test_image_bytes():
    data = png(0)
    assert _image_bytes(data, "goal") == data and _image_bytes(bytearray(data), "goal") == data
    assert _image_bytes(b64(data), "goal") == data
    assert _image_bytes("data:image/png;base64," + b64(data), "goal") == data
    assert status(_image_bytes, "data:image/png;base64" + b64(data), "goal") == (
        400, "goal is a data URL without the comma before its base64 payload")
    assert status(_image_bytes, "abc!", "goal") == (400, "goal is not valid base64")
    assert status(_image_bytes, "QUJD!", "goal") == (400, "goal is not valid base64")  # no character skipped
    assert status(_image_bytes, 12, "goal") == (400, "goal must be a base64 string (JSON) or a file part (multipart)")


def test_a_data_url_is_decoded_after_its_first_comma_only():
    """RFC 2397: the payload is everything after the first comma, so a second comma is a bad
    character in it, not the start of another payload."""
    data = png(0)
    assert _image_bytes("data:;base64," + b64(b"ABC"), "goal") == b"ABC"
    for url in ("data:image/png;base64," + b64(data) + ",QUJD", "data:image/png;base64,QUJD," + b64(data)):
        assert status(_image_bytes, url, "goal") == (400, "goal is not valid base64"), url


def test_decode_image_exact_size_or_preprocess():
    data = png(1)
    np.testing.assert_array_equal(decode_image(data, "goal", HW, False), unit_rgb(data))
    assert status(decode_image, png(2, (24, 40)), "goal image", (32, 48), False) == (
        400, "goal image is 40x24 (WxH); the model needs 48x32 (resize it, or start the server with --preprocess)")
    wide = png(3, (40, 80))
    got = decode_image(wide, "goal", HW, True)
    bgr = cv2.imdecode(np.frombuffer(wide, np.uint8), cv2.IMREAD_COLOR)[:, 14:67]  # the centred 4:3 box
    small = cv2.resize(np.ascontiguousarray(bgr), (32, 32), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(got, ((small[..., ::-1] / np.float32(255)) - np.float32(0.5)) / np.float32(0.5))
    assert status(decode_image, b"\x89PNG not really", "goal", HW, False) == (
        400, "goal cannot be decoded as an image (send JPEG or PNG)")
    assert status(decode_image, "not base64!", "goal image", HW, False) == (400, "goal image is not valid base64")


# ---------------------------------------------------------------------------- whole requests
PARSER = RequestParser(HW, 4, ServeConfig(seed=11, rollout_steps=3))


def test_plan_request():
    ctx = [png(i) for i in range(4)]
    req = PARSER.plan({"context": [b64(c) for c in ctx], "goal": b64(png(9)), "seed": 2, "mu": [0.1, 0.2, 0.3]})
    assert set(req) == {"context", "goal", "seed", "mu", "scale"}
    np.testing.assert_array_equal(req["context"], np.stack([unit_rgb(c) for c in ctx]))  # oldest first, as sent
    np.testing.assert_array_equal(req["goal"], unit_rgb(png(9)))
    assert req["seed"] == 2 and req["scale"] is None
    np.testing.assert_array_equal(req["mu"], np.float32([0.1, 0.2, 0.3]))
    ctype, body = multipart([("context", c) for c in ctx] + [("goal", png(9)), ("scale", b"[0.1, 0.1, 0.1]")])
    m = PARSER.plan(parse_body(ctype, body))
    np.testing.assert_array_equal(m["context"], req["context"])
    assert m["seed"] == 11 and m["mu"] is None  # the server's seed when none is sent
    np.testing.assert_array_equal(m["scale"], np.float32([0.1] * 3))


IMG = b64(png(0))


@pytest.mark.parametrize("fields,words", [
    ({"context": [IMG] * 4}, "missing field 'goal': the goal image"),
    ({"goal": IMG}, "missing field 'context': 4 images, oldest first"),
    ({"goal": [IMG, IMG], "context": [IMG] * 4}, "'goal' must be one image"),
    ({"goal": IMG, "context": [IMG] * 3}, "'context' has 3 images; the model needs exactly 4"),
    ({"goal": IMG, "context": IMG}, "'context' has 1 images"),  # one image where four belong
    ({"goal": IMG, "context": [IMG] * 5}, "'context' has 5 images"),
])
def test_plan_request_errors(fields, words):
    code, msg = status(PARSER.plan, fields)
    assert code == 400 and msg.startswith(words), msg


@pytest.mark.parametrize("extra,want", [
    ({"goal": b64(b"\x89PNG no")}, "goal image cannot be decoded as an image (send JPEG or PNG)"),
    ({"seed": 1.5}, "seed must be an integer, got 1.5"),
    ({"mu": [0, 0]}, "mu must be a list of 3 finite numbers, got [0, 0]"),
    ({"scale": [0, 0, float("nan")]}, "scale must be a list of 3 finite numbers, got [0, 0, nan]"),
])
def test_plan_request_errors_name_the_field(extra, want):
    fields = {"context": [IMG] * 4, "goal": IMG, **extra}
    assert status(PARSER.plan, fields) == (400, want)


def test_plan_request_with_preprocess_takes_any_size():
    """preprocess=True: the context and the goal are cropped and resized, not refused."""
    parser = RequestParser(HW, 4, ServeConfig(preprocess=True))
    wide = [b64(png(i, (40, 80))) for i in range(5)]
    req = parser.plan({"context": wide[:4], "goal": wide[4]})
    assert req["context"].shape == (4, 32, 32, 3) and req["goal"].shape == (32, 32, 3)
    np.testing.assert_array_equal(req["goal"], decode_image(wide[4], "goal", HW, True))
    assert parser.rollout({"context": wide[:4], "actions": [[0, 0, 0]]})["context"].shape == (4, 32, 32, 3)
    assert status(PARSER.plan, {"context": wide[:4], "goal": wide[4]})[0] == 400  # not without preprocess


def test_context_images_are_named_in_errors():
    ctx = [b64(png(i)) for i in range(4)]
    ctx[2] = b64(png(2, (16, 16)))
    assert "context image 2 is 16x16" in status(PARSER.plan, {"context": ctx, "goal": b64(png(9))})[1]


def test_rollout_request():
    ctx = [b64(png(i)) for i in range(4)]
    req = PARSER.rollout({"context": ctx, "actions": [[0.1, 0, 0], [0.2, 0.1, -0.1]]})
    assert set(req) == {"context", "actions", "rel_t", "seed"} and req["seed"] == 11
    np.testing.assert_array_equal(req["actions"], np.float32([[0.1, 0, 0], [0.2, 0.1, -0.1]]))
    np.testing.assert_array_equal(req["rel_t"], np.float32([1 / 128, 1 / 128]))  # NWM's one-frame default
    assert req["context"].shape == (4, 32, 32, 3)
    r = PARSER.rollout({"context": ctx, "actions": [[0, 0, 0]] * 3, "rel_t": 0.5, "seed": 0})
    np.testing.assert_array_equal(r["rel_t"], np.float32([0.5] * 3))
    assert r["seed"] == 0
    r = PARSER.rollout({"context": ctx, "actions": [[0, 0, 0]] * 2, "rel_t": [0.25, 0.75]})
    np.testing.assert_array_equal(r["rel_t"], np.float32([0.25, 0.75]))


@pytest.mark.parametrize("extra,words", [
    ({}, "missing field 'actions': a list of [dx, dy, dyaw] normalised model actions"),
    ({"actions": []}, "'actions' must be 1..3 finite"),
    ({"actions": [[0, 0, 0]] * 4}, "'actions' must be 1..3 finite"),
    ({"actions": [[0, 0]]}, "'actions' must be 1..3 finite [dx, dy, dyaw] triples, got shape (1, 2)"),
    ({"actions": [0, 0, 0]}, "'actions' must be 1..3 finite [dx, dy, dyaw] triples, got shape (3,)"),
    ({"actions": [[0, float("nan"), 0]]}, "'actions' must be 1..3 finite"),
    ({"actions": [[0, "a", 0]]}, "'actions' must be a list of [dx, dy, dyaw] triples"),
    ({"actions": [[0, 0, 0]] * 2, "rel_t": [0.1, 0.2, 0.3]}, "'rel_t' must be a number or a list of 2 numbers"),
    ({"actions": [[0, 0, 0]], "rel_t": "soon"}, "'rel_t' must be a number or a list of 1 numbers"),
    ({"actions": [[0, 0, 0]], "rel_t": float("inf")}, "'rel_t' must be finite"),
    ({"actions": [[0, 0, 0]], "seed": "x"}, "seed must be an integer, got 'x'"),
])
def test_rollout_request_errors(extra, words):
    code, msg = status(PARSER.rollout, {"context": [b64(png(i)) for i in range(4)], **extra})
    assert code == 400 and msg.startswith(words), msg


def test_multipart_rollout_fields_are_json():
    ctype, body = multipart([("context", png(i)) for i in range(4)] + [("actions", json.dumps([[0.1, 0, 0]]).encode()),
                                                                      ("rel_t", b"0.25"), ("seed", b"5")])
    r = PARSER.rollout(parse_body(ctype, body))
    np.testing.assert_array_equal(r["actions"], np.float32([[0.1, 0, 0]]))
    np.testing.assert_array_equal(r["rel_t"], np.float32([0.25]))
    assert r["seed"] == 5


# ---------------------------------------------------------------------------- /rank and batching settings
def rank_fields(cands):
    return {"context": [b64(png(i)) for i in range(4)], "goal": b64(png(9)), "candidates": cands, "seed": 4}


def test_rank_request_pads_each_candidate_to_the_horizon():
    p = RequestParser(HW, 4, ServeConfig(rank_candidates=3))
    r = p.rank(rank_fields([[[0.1, 0, 0], [0.2, 0, 0.1]], [[0.3, 0.1, 0]]]), 3)
    assert r["candidates"].shape == (2, 3, 3) and r["steps"].tolist() == [2, 1] and r["seed"] == 4
    np.testing.assert_array_equal(r["candidates"][0], np.float32([[0.1, 0, 0], [0.2, 0, 0.1], [0, 0, 0]]))
    np.testing.assert_array_equal(r["candidates"][1, 1:], 0)
    np.testing.assert_array_equal(r["goal"], unit_rgb(png(9)))
    # multipart: the candidates are a JSON text field
    r2 = p.rank({**rank_fields(None), "candidates": json.dumps([[[0.3, 0.1, 0]]]).encode()}, 3)
    np.testing.assert_array_equal(r2["candidates"][0, 0], np.float32([0.3, 0.1, 0]))


@pytest.mark.parametrize("cands, words", [
    (None, "'candidates' must be 1..3 candidates"), ([], "'candidates' must be 1..3"),
    ([[[0, 0, 0]]] * 4, "1..3 candidates"), ([[[0, 0]]], "candidate 0 has shape (1, 2)"),
    ([[[0, 0, 0]], [[0, 0, 0]] * 4], "candidate 1 has shape (4, 3)"), ([[[0, "x", 0]]], "candidate 0 is not a list"),
    ([[[0, float("nan"), 0]]], "finite"), ([[]], "candidate 0 has shape (0,)")])
def test_rank_request_errors(cands, words):
    code, msg = status(RequestParser(HW, 4, ServeConfig(rank_candidates=3)).rank, rank_fields(cands), 3)
    assert code == 400 and words in msg, msg


def test_rank_turned_off_and_batching_settings():
    code, msg = status(RequestParser(HW, 4, ServeConfig(rank_candidates=0)).rank, rank_fields([[[0, 0, 0]]]), 3)
    assert code == 404 and "turned off" in msg
    c = ServeConfig(batch_sizes=(1, 3, 8))
    assert c.max_batch == 8 and [c.padded_size(n) for n in (1, 2, 3, 4, 8)] == [1, 3, 3, 8, 8]
    assert ServeConfig().batch_window_ms == 10.0 and ServeConfig().batch_sizes == (1, 2, 4, 8)
    for bad in ((), (0, 2), (4, 2), (2, 2)):
        with pytest.raises(Exception, match="batch_sizes"):
            ServeConfig(batch_sizes=bad)
    with pytest.raises(Exception, match="batch_window_ms"):
        ServeConfig(batch_window_ms=-1)


def test_rank_request_returns_the_plan_fields_and_float32_candidates():
    p = RequestParser(HW, 4, ServeConfig(rank_candidates=3))
    r = p.rank(rank_fields([[[0.1, 0, 0]]]), 3)
    assert set(r) == {"context", "goal", "seed", "candidates", "steps"}
    np.testing.assert_array_equal(r["context"], np.stack([unit_rgb(png(i)) for i in range(4)]))  # oldest first
    assert r["candidates"].dtype == np.float32 and r["steps"].dtype == np.int32  # like /rollout's actions


def test_rank_takes_rank_candidates_candidates_each_up_to_the_horizon():
    """The bounds are inclusive: exactly rank_candidates candidates, a candidate of exactly
    len_traj steps."""
    p = RequestParser(HW, 4, ServeConfig(rank_candidates=3))
    full = [[0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0.1]]
    r = p.rank(rank_fields([full, [[0.4, 0, 0]], full[:2]]), 3)
    assert r["steps"].tolist() == [3, 1, 2]
    np.testing.assert_array_equal(r["candidates"][0], np.float32(full))
    assert "candidate 0 has shape (4, 3); send 1..3 candidates, each a list of 1..3" in status(
        p.rank, rank_fields([full + [[0, 0, 0]]]), 3)[1]


def test_rank_with_one_candidate_is_on_and_with_none_is_off():
    one = RequestParser(HW, 4, ServeConfig(rank_candidates=1))
    r = one.rank(rank_fields([[[0.1, 0, 0]]]), 2)
    assert r["steps"].tolist() == [1] and r["candidates"].shape == (1, 2, 3)
    assert status(one.rank, rank_fields([[[0, 0, 0]]] * 2), 2) == (
        400, "'candidates' must be 1..1 candidates, each a list of 1..2 finite [dx, dy, dyaw] normalised actions")
    off = RequestParser(HW, 4, ServeConfig(rank_candidates=0))
    assert status(off.rank, rank_fields([[[0, 0, 0]]]), 2) == (
        404, "/rank is turned off on this server (rank_candidates = 0)")
