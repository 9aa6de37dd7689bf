"""`ServeConfig`: the settings of the HTTP planning service (mwmjax.serve), from the address it
binds to the batch sizes it compiles for."""

from __future__ import annotations

import dataclasses

from mwmjax.errors import MWMError


@dataclasses.dataclass(frozen=True)
class ServeConfig:
    host: str = "127.0.0.1"
    port: int = 8765  # 0: any free port (see Server.port)
    max_body_bytes: int = 16 * 2**20
    rollout_steps: int = 8  # T the rollout endpoint is compiled for
    queue_size: int = 8  # requests waiting for the worker beyond which /plan and /rollout answer 503
    request_timeout_s: float = 600.0
    preprocess: bool = False  # accept any image size (NWM's crop + resize) instead of exactly the model's
    jpeg_quality: int = 90
    seed: int = 0
    batch_window_ms: float = 10.0  # how long the worker waits for more requests to batch with the first
    batch_sizes: tuple[int, ...] = (1, 2, 4, 8)  # episode counts the planner is compiled for; the largest is the max batch
    rank_candidates: int = 8  # N the /rank endpoint is compiled for (fewer are padded); 0 turns /rank off
    read_timeout_s: float = 30.0  # a whole request (headers and body) must arrive within it, an answer be taken within it
    idle_timeout_s: float = 10.0  # a kept-alive connection waiting longer for its next request is closed
    max_connections: int = 128  # open connections beyond which a new one is answered 503 at once and closed
    token: str | None = dataclasses.field(default=None, repr=False)  # required as "Authorization: Bearer <token>"
    insecure: bool = False  # allow a non-loopback host without a token

    def __post_init__(self):
        if self.rollout_steps < 1 or self.queue_size < 1 or self.max_body_bytes < 1 or self.max_connections < 1:
            raise MWMError("ServeConfig: rollout_steps, queue_size, max_body_bytes and max_connections must be >= 1")
        if not (self.read_timeout_s > 0 and self.idle_timeout_s > 0):  # also refuses NaN
            raise MWMError(f"ServeConfig: read_timeout_s and idle_timeout_s must be > 0 seconds, got "
                           f"{self.read_timeout_s} and {self.idle_timeout_s}")
        if self.token is not None and (not self.token or not all("!" <= ch <= "~" for ch in self.token)):
            raise MWMError("the service token (--token or MWM_SERVE_TOKEN) must be a non-empty string of printable "
                           "ASCII without spaces, e.g. from `python -c 'import secrets; print(secrets.token_urlsafe())'`")
        if not self.batch_sizes or min(self.batch_sizes) < 1 or list(self.batch_sizes) != sorted(set(self.batch_sizes)):
            raise MWMError(f"ServeConfig.batch_sizes must be increasing positive integers, got {self.batch_sizes}")
        if self.batch_window_ms < 0 or self.rank_candidates < 0:
            raise MWMError("ServeConfig: batch_window_ms and rank_candidates must be >= 0")

    @property
    def max_batch(self) -> int:
        return self.batch_sizes[-1]

    def padded_size(self, n: int) -> int:
        """The smallest compiled batch size that holds n requests."""
        return next(b for b in self.batch_sizes if b >= n)
