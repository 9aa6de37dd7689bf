"""A robot-facing inference service over HTTP (standard library only: http.server).

Endpoints (JSON responses; localhost by default):

    GET  /health   -> {"status": "ok", "image_size": [H, W], "context_size": n, "queue_depth": q, ...}
    POST /plan     -> the CEM plan towards a goal image
    POST /rollout  -> predicted frames for a given action sequence
    POST /rank     -> scores of given candidate action sequences and the best of them

Request bodies are either JSON with base64-encoded images or multipart/form-data with image
files. Images are JPEG (or PNG) at exactly the model's image size, RGB, unless the server runs
with `preprocess=True` (NWM's transform: centre-crop to 4:3 and resize any size).

/plan, JSON:   {"context": [<b64>, ... n frames, oldest first], "goal": <b64>,
                "seed": 0, "mu": [dx, dy, yaw], "scale": [dx, dy, yaw]}         (seed, mu, scale optional)
      multipart: files "context" (n parts, oldest first) and "goal"; optional text fields
                "seed", "mu", "scale" (JSON lists)
   -> {"deltas": (L, 3) normalised per-step model actions, "waypoints": (L, 2) NWM positions in
       spacing units, "poses": (L, 3) metres and radians in the current robot frame,
       "yaw": final yaw, "score": −LPIPS of the plan's predicted terminal frame to the goal,
       "best_score", "terminal_frame": <b64 JPEG>, "timing_ms": {"queue", "plan", "total"}}
/rank, JSON:   {"context": [...], "goal": <b64>, "candidates": [[[dx, dy, dyaw], ...], ...], "seed": 0}
                (1..rank_candidates candidates of 1..L normalised per-step actions each; multipart:
                files "context", "goal", text field "candidates" (JSON))
   -> {"scores": (N,), "best": index, "best_score", "best_waypoints", "best_poses", "timing_ms"}
/rollout, JSON: {"context": [...], "actions": [[dx, dy, dyaw], ...] (1..T normalised model
                actions, one per predicted frame), "rel_t": 0.0078125 or a list, "seed": 0}
      multipart: files "context"; text field "actions" (JSON), optional "rel_t", "seed"
   -> {"frames": [<b64 JPEG>, ...], "timing_ms": {...}}

The package, one job per module:
- `config`: `ServeConfig`, every setting of the service;
- `parsing`: request bodies (JSON or multipart) and their fields into validated arrays
  (`RequestParser`), images decoded and encoded; needs no model;
- `service`: `PlanService`, the compiled planner, ranker and rollout answering parsed requests;
- `server`: `Server`, the HTTP front end: connections, timeouts, the bearer token, and the worker
  thread that batches requests for the service.
"""
