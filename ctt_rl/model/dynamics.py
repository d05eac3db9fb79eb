"""Bounded unicycle dynamics for vehicles (DESIGN §3, decoder): pure, batched torch.

The CTT decoder outputs per-step accelerations and yaw rates; :func:`rollout` integrates
them into positions, headings and speeds, enforcing the reference bounds
(:class:`DynamicsBounds`). :func:`inverse` recovers the controls of a trajectory by
finite differences (to fit ground-truth controls).

Integration scheme (one step of length ``dt``, state ``(p_t, psi_t, v_t)``):

1. ``a = clamp(a_t, accel)``;
2. ``v_{t+1} = clamp(v_t + a dt, speed)``;
3. ``w = clamp(w_t, -yaw_rate_limit(v_t), yaw_rate_limit(v_t))``;
4. ``psi_{t+1} = psi_t + w dt``;
5. ``p_{t+1} = p_t + (v_t + v_{t+1}) / 2 * [cos, sin]((psi_t + psi_{t+1}) / 2) * dt``
   (midpoint / trapezoidal rule in speed and heading).

With constant speed and yaw rate the points lie exactly on a circle whose radius exceeds
``v / w`` by the factor ``x / sin(x)``, ``x = w dt / 2`` (``1.0004`` for ``w dt = 0.1``).
Speeds and accelerations are recovered exactly by :func:`inverse`.

All clamps are ``torch.clamp`` (hard): the gradient is the identity where a bound is not
active and zero where it is.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ctt_rl.geometry import wrap_angle

__all__ = ["DEFAULT_BOUNDS", "DynamicsBounds", "inverse", "rollout", "yaw_rate_limit"]


@dataclass(frozen=True)
class DynamicsBounds:
    """Control and state bounds of the vehicle unicycle (CTT reference values).

    The yaw-rate bound is ``max(yaw_rate_min, min(yaw_rate_per_speed * |v|,
    lateral_accel / |v|))``: turning needs speed at low speed, and the lateral
    acceleration ``|v| * w`` is capped at high speed.

    Attributes:
        accel: ``(min, max)`` longitudinal acceleration [m/s²].
        speed: ``(min, max)`` signed speed [m/s] (negative = reversing).
        yaw_rate_min: yaw-rate bound floor [rad/s].
        yaw_rate_per_speed: low-speed yaw-rate gain [rad/m].
        lateral_accel: high-speed lateral-acceleration cap [m/s²].
    """

    accel: tuple[float, float] = (-6.0, 4.0)
    speed: tuple[float, float] = (-10.0, 30.0)
    yaw_rate_min: float = 0.1
    yaw_rate_per_speed: float = 0.5
    lateral_accel: float = 8.0


DEFAULT_BOUNDS = DynamicsBounds()


def yaw_rate_limit(speed: torch.Tensor, bounds: DynamicsBounds = DEFAULT_BOUNDS) -> torch.Tensor:
    """Largest admissible ``|yaw rate|`` at a speed.

    Args:
        speed: any shape [m/s] (signed).
        bounds: dynamics bounds.

    Returns:
        Same shape [rad/s], ``max(0.1, min(0.5 |v|, 8 / |v|))`` with the default bounds;
        finite at ``v = 0`` (where it is the floor ``0.1``).
    """
    v = speed.abs()
    low = bounds.yaw_rate_per_speed * v
    high = bounds.lateral_accel / v.clamp_min(1e-6)
    return torch.minimum(low, high).clamp_min(bounds.yaw_rate_min)


def rollout(
    xy0: torch.Tensor,
    heading0: torch.Tensor,
    speed0: torch.Tensor,
    accel: torch.Tensor,
    yaw_rate: torch.Tensor,
    dt: float,
    bounds: DynamicsBounds = DEFAULT_BOUNDS,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Integrate bounded unicycle controls from an initial state (see the module doc).

    Args:
        xy0: ``(..., 2)`` initial position [m].
        heading0: ``(...)`` initial heading [rad].
        speed0: ``(...)`` initial signed speed [m/s] (not clamped itself).
        accel: ``(..., Tf)`` requested accelerations [m/s²].
        yaw_rate: ``(..., Tf)`` requested yaw rates [rad/s].
        dt: step [s].
        bounds: dynamics bounds.

    Returns:
        ``(xy, heading, speed)``: ``(..., Tf, 2)`` [m], ``(..., Tf)`` [rad] wrapped to
        ``[-pi, pi)``, ``(..., Tf)`` [m/s]: the ``Tf`` states after the initial one.
        Differentiable in every input.
    """
    shape = torch.broadcast_shapes(heading0.shape, speed0.shape, xy0.shape[:-1])
    a_lo, a_hi = bounds.accel
    v_lo, v_hi = bounds.speed
    accel = accel.clamp(a_lo, a_hi)
    p = xy0.expand(*shape, 2)
    psi = heading0.expand(shape)
    v = speed0.expand(shape)
    xs, hs, vs = [], [], []
    for t in range(accel.shape[-1]):
        v_new = (v + accel[..., t] * dt).clamp(v_lo, v_hi)
        lim = yaw_rate_limit(v, bounds)
        w = torch.maximum(torch.minimum(yaw_rate[..., t], lim), -lim)
        psi_new = psi + w * dt
        v_mid = 0.5 * (v + v_new)
        psi_mid = 0.5 * (psi + psi_new)
        step = torch.stack([torch.cos(psi_mid), torch.sin(psi_mid)], -1) * (v_mid * dt)[..., None]
        p = p + step
        psi, v = psi_new, v_new
        xs.append(p)
        hs.append(psi)
        vs.append(v)
    if not xs:
        empty = xy0.new_zeros(*shape, 0)
        return xy0.new_zeros(*shape, 0, 2), empty, empty.clone()
    return torch.stack(xs, -2), wrap_angle(torch.stack(hs, -1)), torch.stack(vs, -1)


def inverse(
    xy: torch.Tensor,
    heading: torch.Tensor,
    speed: torch.Tensor | None,
    dt: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Controls of a trajectory by finite differences (the inverse of :func:`rollout`).

    ``accel_t = (v_{t+1} - v_t) / dt``, ``yaw_rate_t = wrap(psi_{t+1} - psi_t) / dt``.
    The result is not clamped to any bounds; inside the bounds
    ``inverse(cat([x0, rollout(x0, u)]))`` returns ``u``.

    Args:
        xy: ``(..., T, 2)`` positions [m]; used only when ``speed`` is ``None``: then
            frame ``t``'s speed is approximated by the mean speed of the step ending
            there (displacement projected on the mid heading, over ``dt``; frame 0
            copies frame 1).
        heading: ``(..., T)`` [rad].
        speed: ``(..., T)`` signed speed [m/s], or ``None``.
        dt: step [s].

    Returns:
        ``(accel, yaw_rate)``: ``(..., T - 1)`` [m/s²] and ``(..., T - 1)`` [rad/s].
    """
    if speed is None:
        d = xy[..., 1:, :] - xy[..., :-1, :]
        mid = heading[..., :-1] + 0.5 * wrap_angle(heading[..., 1:] - heading[..., :-1])
        v = (d[..., 0] * torch.cos(mid) + d[..., 1] * torch.sin(mid)) / dt
        speed = torch.cat([v[..., :1], v], -1)
    accel = (speed[..., 1:] - speed[..., :-1]) / dt
    yaw_rate = wrap_angle(heading[..., 1:] - heading[..., :-1]) / dt
    return accel, yaw_rate
