"""Request parsing for the service: a body (JSON with base64 images, or multipart/form-data with
image files) into fields, and the fields of /plan, /rank and /rollout into the validated arrays
and options the service computes with (`RequestParser`). Runs in the handler threads and needs
only the model's image size and context length, so it is tested without compiling a model.

Images are JPEG (or PNG) at exactly the model's image size, RGB, unless the service runs with
`preprocess=True` (NWM's transform: centre-crop to 4:3 and resize any size). A bad field raises
`RequestError` with the HTTP status and a message saying what to send instead."""

from __future__ import annotations

import base64
import binascii
import dataclasses
import json
import math
from email.parser import BytesParser
from email.policy import HTTP

import numpy as np

from mwmjax.data.transforms import decode_bgr, encode_image, preprocess_bgr, to_uint8, to_unit_range
from mwmjax.planning.rollout import REL_T_SCALE
from mwmjax.serve.config import ServeConfig


class RequestError(Exception):
    """A client error: HTTP status and message."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status

def parse_body(content_type: str, body: bytes) -> dict:
    """JSON or multipart/form-data -> {field: value}; multipart fields are bytes (files and
    text), repeated fields become lists."""
    ctype = (content_type or "").split(";")[0].strip().lower()
    if ctype in ("application/json", ""):
        try:
            data = json.loads(body.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise RequestError(400, f"body is not valid JSON: {e}") from None
        if not isinstance(data, dict):
            raise RequestError(400, "the JSON body must be an object")
        return data
    if ctype == "multipart/form-data":
        msg = BytesParser(policy=HTTP).parsebytes(b"Content-Type: " + content_type.encode("latin-1") + b"\r\n\r\n" + body)
        if not msg.is_multipart():
            raise RequestError(400, "malformed multipart/form-data body (check the boundary)")
        fields: dict = {}
        for part in msg.iter_parts():
            name = part.get_param("name", header="content-disposition")
            if not name:
                continue
            value = part.get_payload(decode=True) or b""
            if name in fields:
                fields[name] = (fields[name] if isinstance(fields[name], list) else [fields[name]]) + [value]
            else:
                fields[name] = value
        return fields
    raise RequestError(415, f"unsupported Content-Type {ctype!r}: send application/json or multipart/form-data")


def _json_field(fields: dict, name: str, default=None):
    """A field that is JSON in multipart (bytes) or already decoded in a JSON body."""
    if name not in fields:
        return default
    v = fields[name]
    if isinstance(v, (bytes, bytearray)):
        try:
            return json.loads(v.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise RequestError(400, f"field {name!r} must be JSON (e.g. [0.1, 0, 0] or 3)") from None
    return v


def _image_bytes(v, what: str) -> bytes:
    if isinstance(v, (bytes, bytearray)):
        return bytes(v)
    if isinstance(v, str):
        if v.startswith("data:") and "," not in v:
            raise RequestError(400, f"{what} is a data URL without the comma before its base64 payload")
        s = v.split(",", 1)[1] if v.startswith("data:") else v
        try:
            return base64.b64decode(s, validate=True)
        except (binascii.Error, ValueError):
            raise RequestError(400, f"{what} is not valid base64") from None
    raise RequestError(400, f"{what} must be a base64 string (JSON) or a file part (multipart)")


def decode_image(v, what: str, hw: tuple[int, int], preprocess: bool) -> np.ndarray:
    """Encoded image -> (H, W, 3) float32 RGB in [−1, 1]."""
    img = decode_bgr(_image_bytes(v, what))
    if img is None:
        raise RequestError(400, f"{what} cannot be decoded as an image (send JPEG or PNG)")
    if preprocess:
        return preprocess_bgr(img, hw)
    if img.shape[:2] != tuple(hw):
        raise RequestError(400, f"{what} is {img.shape[1]}x{img.shape[0]} (WxH); the model needs {hw[1]}x{hw[0]} "
                                "(resize it, or start the server with --preprocess)")
    return to_unit_range(np.ascontiguousarray(img[..., ::-1]))


def encode_jpeg(img, quality: int) -> str:
    """(H, W, 3) in [−1, 1] -> base64 JPEG."""
    return base64.b64encode(encode_image(to_uint8(img), ".jpg", quality)).decode("ascii")


def _vec3(v, name: str):
    if v is None:
        return None
    try:
        a = np.asarray(v, np.float32)
    except (TypeError, ValueError):
        raise RequestError(400, f"{name} must be a list of 3 numbers") from None
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise RequestError(400, f"{name} must be a list of 3 finite numbers, got {v!r}")
    return a


SEED_RANGE = (0, 2**32)  # a request's seed: PRNGKey(seed) folds larger ones onto these keys


def _int(v, name: str, default: int, bounds: tuple[int, int] | None = None) -> int:
    """An integer field (a float with an integer value counts), default when absent; with bounds
    (lo, hi) it must lie in [lo, hi)."""
    if v is None:
        return default
    if (isinstance(v, bool) or not isinstance(v, (int, float)) or (isinstance(v, float) and not math.isfinite(v))
            or int(v) != v):
        raise RequestError(400, f"{name} must be an integer, got {v!r}")
    if bounds is not None and not bounds[0] <= int(v) < bounds[1]:
        raise RequestError(400, f"{name} must lie in [{bounds[0]}, {bounds[1]}), got {int(v)}")
    return int(v)


@dataclasses.dataclass(frozen=True)
class RequestParser:
    """Validation of /plan and /rollout fields (in the handler threads) into the arrays and
    options the service computes with; needs only the model's image size (H, W) and context
    length, so it is tested without compiling a model."""

    hw: tuple[int, int]
    ctx_n: int
    cfg: ServeConfig = ServeConfig()

    def context(self, fields: dict) -> np.ndarray:
        if "context" not in fields:
            raise RequestError(400, f"missing field 'context': {self.ctx_n} images, oldest first")
        ctx = fields["context"]
        ctx = ctx if isinstance(ctx, list) else [ctx]
        if len(ctx) != self.ctx_n:
            raise RequestError(400, f"'context' has {len(ctx)} images; the model needs exactly {self.ctx_n} (oldest first)")
        return np.stack([decode_image(v, f"context image {i}", self.hw, self.cfg.preprocess) for i, v in enumerate(ctx)])

    def plan(self, fields: dict) -> dict:
        if "goal" not in fields:
            raise RequestError(400, "missing field 'goal': the goal image")
        goal = fields["goal"]
        if isinstance(goal, list):
            raise RequestError(400, "'goal' must be one image")
        return {"context": self.context(fields), "goal": decode_image(goal, "goal image", self.hw, self.cfg.preprocess),
                "seed": _int(_json_field(fields, "seed"), "seed", self.cfg.seed, SEED_RANGE),
                "mu": _vec3(_json_field(fields, "mu"), "mu"), "scale": _vec3(_json_field(fields, "scale"), "scale")}

    def rank(self, fields: dict, len_traj: int) -> dict:
        """-> context, goal, candidates (N, L, 3) zero-padded to L = len_traj, steps (N,), seed."""
        n_max = self.cfg.rank_candidates
        if n_max < 1:
            raise RequestError(404, "/rank is turned off on this server (rank_candidates = 0)")
        out = self.plan({k: v for k, v in fields.items() if k in ("context", "goal", "seed")})
        cands = _json_field(fields, "candidates")
        shape = f"1..{n_max} candidates, each a list of 1..{len_traj} finite [dx, dy, dyaw] normalised actions"
        if not isinstance(cands, list) or not 1 <= len(cands) <= n_max:
            raise RequestError(400, f"'candidates' must be {shape}")
        padded, steps = np.zeros((len(cands), len_traj, 3), np.float32), np.zeros(len(cands), np.int32)
        for i, c in enumerate(cands):
            try:
                a = np.asarray(c, np.float32)
            except (TypeError, ValueError):
                raise RequestError(400, f"candidate {i} is not a list of [dx, dy, dyaw] triples; send {shape}") from None
            if a.ndim != 2 or a.shape[1] != 3 or not 1 <= len(a) <= len_traj or not np.all(np.isfinite(a)):
                raise RequestError(400, f"candidate {i} has shape {a.shape}; send {shape}")
            padded[i, :len(a)], steps[i] = a, len(a)
        return {"context": out["context"], "goal": out["goal"], "seed": out["seed"], "candidates": padded, "steps": steps}

    def rollout(self, fields: dict) -> dict:
        acts = _json_field(fields, "actions")
        if acts is None:
            raise RequestError(400, "missing field 'actions': a list of [dx, dy, dyaw] normalised model actions")
        try:
            a = np.asarray(acts, np.float32)
        except (TypeError, ValueError):
            raise RequestError(400, "'actions' must be a list of [dx, dy, dyaw] triples") from None
        t = self.cfg.rollout_steps
        if a.ndim != 2 or a.shape[1] != 3 or not 1 <= len(a) <= t or not np.all(np.isfinite(a)):
            raise RequestError(400, f"'actions' must be 1..{t} finite [dx, dy, dyaw] triples, got shape {a.shape}")
        rel = _json_field(fields, "rel_t", 1.0 / REL_T_SCALE)
        try:
            r = np.broadcast_to(np.asarray(rel, np.float32), (len(a),))
        except (TypeError, ValueError):
            raise RequestError(400, f"'rel_t' must be a number or a list of {len(a)} numbers") from None
        if not np.all(np.isfinite(r)):
            raise RequestError(400, "'rel_t' must be finite")
        return {"context": self.context(fields), "actions": a, "rel_t": r,
                "seed": _int(_json_field(fields, "seed"), "seed", self.cfg.seed, SEED_RANGE)}
