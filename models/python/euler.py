"""The flow sampler's Euler time grid, without torch (the compiler's EulerGrid, which rounds
each time and step to f32; ONNX metadata blind.euler_steps and blind.euler_schedule), and the
sampler on an onnxruntime session for the scripts that run the ONNX graphs."""

from __future__ import annotations

import numpy as np


def euler_grid(steps: int, schedule: str) -> list[tuple[float, float]]:
    """(t_i, dt_i) of the sampler's Euler steps: "uniform" (t_i = i/N) or "power:P"
    (t_i = 1 - (1 - i/N)^P, 0 < P <= 16, as the compiler accepts). ValueError otherwise."""
    schedule = schedule.strip()
    if schedule == "uniform":
        return [(i / steps, 1.0 / steps) for i in range(steps)]
    if not schedule.startswith("power:"):
        raise ValueError(f"Euler schedule '{schedule}': expected 'uniform' or 'power:P'")
    p = float(schedule.removeprefix("power:"))
    if not 0.0 < p <= 16.0:
        raise ValueError(f"Euler schedule '{schedule}': P must be in (0, 16]")
    t = [1.0 - (1.0 - i / steps) ** p for i in range(steps + 1)]
    return [(t[i], t[i + 1] - t[i]) for i in range(steps)]


def model_grid(meta: dict[str, str], steps: int | None = None) -> list[tuple[np.float32, np.float32]]:
    """The grid of an ONNX flow head's metadata (blind.euler_steps, or `steps`, and
    blind.euler_schedule, uniform without it), each time and step rounded to f32 as the
    generated `sample` holds them."""
    n = steps or int(meta["blind.euler_steps"])
    schedule = meta.get("blind.euler_schedule", "uniform")
    return [(np.float32(t), np.float32(d)) for t, d in euler_grid(n, schedule)]


def velocity(flow, tokens: np.ndarray, x: np.ndarray, t) -> np.ndarray:
    """One evaluation of the flow head on an onnxruntime session: every candidate of `x` at t."""
    return flow.run(["velocity"], {"tokens": tokens, "x_t": x, "t": np.full(x.shape[0], t, np.float32)})[0]


def sample_ort(flow, tokens: np.ndarray, x: np.ndarray, grid) -> np.ndarray:
    """The sampler on an onnxruntime session of the flow head: x += dt * velocity(x, t) over
    `grid` (pairs of f32 t, dt), from the bases `x` [K, steps, 2]; returns the end state
    (in traj_scale units)."""
    for t, dt in grid:
        x = x + dt * velocity(flow, tokens, x, t)
    return x


def sample_ort_midpoint(flow, tokens: np.ndarray, x: np.ndarray, evals: int, schedule: str) -> np.ndarray:
    """The explicit midpoint rule (second order) with `evals` velocity evaluations (even): the
    `evals / 2` intervals (t, h) of `schedule`, each x += h * velocity(x + h/2 * velocity(x, t),
    t + h/2). No evaluation at t = 1. In f32 like `sample_ort`; not what the compiler generates."""
    if evals < 2 or evals % 2:
        raise ValueError(f"midpoint: {evals} velocity evaluations (need an even count >= 2)")
    for t, h in euler_grid(evals // 2, schedule):
        t, h = np.float32(t), np.float32(h)
        xm = x + np.float32(0.5) * h * velocity(flow, tokens, x, t)
        x = x + h * velocity(flow, tokens, xm, t + np.float32(0.5) * h)
    return x
