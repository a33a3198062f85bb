"""The flow sampler's Euler time grid, without torch (the compiler's EulerGrid, which rounds
each time and step to f32; ONNX metadata blind.euler_steps and blind.euler_schedule)."""

from __future__ import annotations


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
