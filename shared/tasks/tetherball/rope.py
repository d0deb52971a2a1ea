"""The rope: a taut, slightly elastic tether that winds around the pole as the ball goes round.

Why not a chain of links in pybullet: we tried both. A reduced-coordinate chain (12 spherical
joints, 10 g links, a 120 g ball) gained energy and flew over the pole within half a second at
240 Hz; a chain of free spheres held by point-to-point constraints stretched to three times
its length under the ball's weight. So the rope is geometry plus a force, the issue's second
option: "a tether constraint whose free length and pivot height follow the wrapping".

The geometry is exact for a thin rope on a frictionless cylinder of radius r (the pole). The
rope leaves the pole tangentially at the *pivot* T, at azimuth alpha and height h, and runs
straight to the ball. Winding by d(alpha) lays an arc r |d alpha| on the pole with the slope the
free rope has at T, so the pivot moves down (or up, for a ball above it) and the free length
shrinks by the arc's length. Unwinding retraces the stored helix exactly. The ball feels
k (D - l) + c dD/dt along the rope when its distance D from T exceeds the free length l, and
nothing when the rope is slack.

This is not the analytical player's model (its eqs. 1-5): that ignores the pole's radius in the
horizontal plane, assumes an inextensible rope that is never slack, and knows nothing of the
ball's collisions with paddles or the pole, of air drag or of the rope's stretch.

Pure numpy and math: :class:`RopeState` is an immutable value and :func:`advance_rope` returns a
new one.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from shared.tasks.tetherball.params import TetherballParams

HELIX_RESOLUTION = 0.05  # rad of winding per stored row of the wound profile


@dataclasses.dataclass(frozen=True)
class RopeState:
    """How much rope is wound and where it leaves the pole.

    ``psi`` is the wound angle (radians; > 0 wound counter-clockwise seen from above, starting
    at the tie), ``helix`` the wound profile as rows (|psi|, pivot height, wound length), from
    the tie outward; its last row is the current pivot.
    """

    psi: float
    helix: tuple[tuple[float, float, float], ...]

    @property
    def pivot_height(self) -> float:
        return self.helix[-1][1]

    @property
    def wound_length(self) -> float:
        return self.helix[-1][2]

    @property
    def windings(self) -> float:
        """Signed turns around the pole (> 0 counter-clockwise)."""
        return self.psi / math.tau


def unwound_rope(world: TetherballParams) -> RopeState:
    return RopeState(0.0, ((0.0, world.pole_height, 0.0),))


def free_length(world: TetherballParams, rope: RopeState) -> float:
    return world.rope_length - rope.wound_length


def pivot_point(world: TetherballParams, rope: RopeState) -> np.ndarray:
    """Where the free rope starts: the tie when nothing is wound, else the tangent point."""
    alpha = world.tie_azimuth + rope.psi
    r = world.pole_radius
    return np.array([r * math.cos(alpha), r * math.sin(alpha), rope.pivot_height])


def _tangent_azimuth(world: TetherballParams, ball: np.ndarray, sign: float) -> float:
    """Azimuth of the point where a rope wound in direction ``sign`` leaves the pole for a ball
    at ``ball`` (a ball touching the pole: the point under it)."""
    rho = math.hypot(ball[0], ball[1])
    beta = math.atan2(ball[1], ball[0])
    if rho <= world.pole_radius:
        return beta
    return beta - sign * math.acos(world.pole_radius / rho)


def advance_rope(world: TetherballParams, rope: RopeState, ball: np.ndarray) -> RopeState:
    """The rope after the ball moved to ``ball`` [3]: wind on or off to the new tangent point."""
    r = world.pole_radius
    tie = world.tie_azimuth
    if rope.psi == 0.0:
        # Straight from the tie while the ball is on the outside of the tie's tangent plane;
        # once it passes behind, the rope starts to wind on the side it went.
        outward = np.array([math.cos(tie), math.sin(tie)])
        rel = ball[:2] - r * outward
        if float(rel @ outward) >= 0.0:
            return rope
        side = float(rel @ np.array([-outward[1], outward[0]]))
        sign = 1.0 if side >= 0.0 else -1.0
    else:
        sign = math.copysign(1.0, rope.psi)
    alpha_old = tie + rope.psi
    alpha = _tangent_azimuth(world, ball, sign)
    psi = rope.psi + math.remainder(alpha - alpha_old, math.tau)
    if psi * sign <= 0.0:  # wound back past the tie: straight from the tie again
        return unwound_rope(world)
    depth = abs(psi)
    helix = list(rope.helix)
    if depth > helix[-1][0]:  # winding on: lay an arc with the free rope's slope at the pivot
        pivot = pivot_point(world, rope)
        rel = ball - pivot
        horizontal = max(math.hypot(rel[0], rel[1]), 1e-6)
        arc = r * (depth - helix[-1][0])
        slope = rel[2] / horizontal  # < 0: the ball hangs below the pivot, the helix goes down
        height = min(world.pole_height, max(0.0, helix[-1][1] + arc * slope))
        length = helix[-1][2] + arc * math.sqrt(1.0 + slope * slope)
        row = (depth, height, length)
        if len(helix) > 1 and depth - helix[-2][0] < HELIX_RESOLUTION:
            helix[-1] = row  # keep the stored profile short: one row per HELIX_RESOLUTION
        else:
            helix.append(row)
    else:  # winding off: retrace the stored helix back to this depth
        while len(helix) > 1 and helix[-2][0] >= depth:
            helix.pop()
        if len(helix) > 1:
            (d0, h0, w0), (d1, h1, w1) = helix[-2], helix[-1]
            f = (depth - d0) / (d1 - d0) if d1 > d0 else 0.0
            helix[-1] = (depth, h0 + f * (h1 - h0), w0 + f * (w1 - w0))
    if helix[-1][2] >= world.rope_length - world.ball_radius:
        # Wound up to the ball: it cannot wind further (the ball would sit on the pole).
        return rope
    return RopeState(psi, tuple(helix))


def rope_force(
    world: TetherballParams, rope: RopeState, ball: np.ndarray, velocity: np.ndarray
) -> np.ndarray:
    """The rope's pull on the ball [3] (zero when slack)."""
    pivot = pivot_point(world, rope)
    rel = ball - pivot
    distance = float(np.linalg.norm(rel))
    stretch = distance - free_length(world, rope)
    if stretch <= 0.0 or distance < 1e-9:
        return np.zeros(3)
    unit = rel / distance
    damping = 2.0 * world.rope_damping_ratio * math.sqrt(world.rope_stiffness * world.ball_mass)
    tension = world.rope_stiffness * stretch + damping * max(0.0, float(velocity @ unit))
    return -tension * unit
