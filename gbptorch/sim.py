"""Simulated range scans and synthetic robot runs.

:class:`ScanSimulator` turns a ray caster into a sensor with the physical error sources of range
finders (Probabilistic Robotics §6.3): Gaussian noise on hits, unexpected obstacles (short
readings), failures (max-range readings) and random readings, plus optional people: circles
that are not in the map, intersected analytically with every beam.

Convention:
    ``simulate(poses (P, 3), angles (B,)) -> LaserScan`` with ``ranges (P, B)``; poses are
    *robot* poses in the world frame, the sensor sits at ``sensor_offset`` on the robot. Each
    beam independently takes one source: with probability ``p_short`` a short reading
    ``z ~ lambda e^{-lambda z}`` truncated to ``[0, z*]``; with ``p_max`` a failure; with
    ``p_rand`` a reading uniform on ``[0, range_max)``; otherwise a hit ``z* + N(0, sigma_hit^2)``
    clamped to ``[0, range_max]``. ``z*`` is the cast range, shortened by people. A beam whose
    ``z*`` is ``range_max`` (nothing within range) returns a max reading when it "hits".

    Output (ROS REP 117): max-range readings (failures, beams without a return, noisy hits at or
    beyond ``range_max``) are ``+inf`` by default, to exercise every consumer's REP-117 path;
    ``max_as_inf=False`` emits ``range_max`` instead. Readings below ``range_min`` are ``-inf``
    (too close; masked out by every model).

    Randomness: every call draws the same random tensors in the same order from ``generator``
    whatever the probabilities, so the same seed gives the same scans.

Runs: :func:`simulate_run` follows waypoints (:class:`Trajectory`), simulates noisy odometry with
the odometry motion model (the true increment's ``rot1, trans, rot2`` corrupted as in the
book's sampler and composed onto the previous odometry pose, so odometry drifts in its own
frame) and one scan per pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Sequence, Union

import torch
from torch import Tensor

from gbptorch.geometry import sensor_to_world, wrap_angle
from gbptorch.maps.grid import OccupancyGrid
from gbptorch.motion import OdometryMotionModel
from gbptorch.scans import LaserScan

__all__ = ["People", "ScanSimulator", "ray_circle_ranges", "Trajectory", "SimulatedRun", "simulate_run"]


# ---------------------------------------------------------------------------------- people
@dataclass
class People:
    """Circular obstacles that are not in the map (people, moving or standing).

    Args:
        centres: ``(K, 2)`` world positions at step 0, or ``(P, K, 2)`` one set per scored pose.
        radius: a scalar or ``(K,)`` radii (m), default 0.25.
        velocities: optional ``(K, 2)`` m per step; :meth:`at` moves the people linearly (they
            are not stopped by walls: choose paths in free space).
        solid: a sensor inside a circle sees 0 (default); ``False``: it sees through that
            circle (unmapped objects of a simulated world that a planned path may cross).
    """

    centres: Tensor
    radius: Union[float, Tensor] = 0.25
    velocities: Optional[Tensor] = None
    solid: bool = True

    def __post_init__(self) -> None:
        self.centres = torch.as_tensor(self.centres, dtype=torch.float32)
        if self.centres.dim() not in (2, 3) or self.centres.shape[-1] != 2:
            raise ValueError(f"people centres must be (K, 2) or (P, K, 2), got {tuple(self.centres.shape)}")
        self.radius = torch.as_tensor(self.radius, dtype=self.centres.dtype)
        if bool((self.radius <= 0).any()):
            raise ValueError("people radii must be positive")
        if self.velocities is not None:
            self.velocities = torch.as_tensor(self.velocities, dtype=self.centres.dtype)

    @property
    def num_people(self) -> int:
        return int(self.centres.shape[-2])

    def at(self, steps: Tensor) -> "People":
        """People at time steps ``steps (T,)``: centres ``(T, K, 2)``."""
        steps = torch.as_tensor(steps, dtype=self.centres.dtype)
        c = self.centres if self.centres.dim() == 2 else self.centres[0]
        if self.velocities is None:
            cs = c[None].expand(steps.shape[0], -1, -1)
        else:
            cs = c[None] + steps[:, None, None] * self.velocities[None]
        return People(cs, self.radius, solid=self.solid)


def ray_circle_ranges(origins: Tensor, directions: Tensor, centres: Tensor, radius: Tensor,
                      solid: bool = True) -> Tensor:
    """Distance along each ray to the first circle it meets.

    Args:
        origins: ``(P, 2)`` ray origins (world).
        directions: ``(P, B)`` world ray angles.
        centres: ``(K, 2)`` or ``(P, K, 2)`` circle centres.
        radius: scalar or ``(K,)`` radii.

    Returns:
        ``(P, B)``: the smallest ``t >= 0`` with ``|o + t d - c| = r`` over the circles, ``0`` for
        an origin inside a circle (``solid=False``: that circle is ignored), ``+inf`` for a ray
        that misses every circle.
    """
    dt = origins.dtype
    centres = centres.to(device=origins.device, dtype=dt)
    if centres.dim() == 2:
        centres = centres[None]  # (1, K, 2)
    r = torch.as_tensor(radius, dtype=dt, device=origins.device).reshape(-1)  # (K,) or (1,)
    rel = centres - origins[:, None, :]  # (P|1, K, 2): circle centre relative to the origin
    dx, dy = torch.cos(directions), torch.sin(directions)  # (P, B)
    proj = dx[:, :, None] * rel[:, None, :, 0] + dy[:, :, None] * rel[:, None, :, 1]  # (P, B, K)
    dist2 = (rel * rel).sum(-1)[:, None, :]  # (P, 1, K)
    disc = r[None, None, :] ** 2 - (dist2 - proj * proj)  # r^2 - perpendicular distance^2
    sq = torch.sqrt(disc.clamp(min=0))
    near, far = proj - sq, proj + sq
    inside = dist2 <= r[None, None, :] ** 2
    t = torch.where(inside, torch.zeros_like(near), near)
    ok = (disc >= 0) & (far >= 0) & (inside | (near >= 0))
    if not solid:
        ok = ok & ~inside
    t = torch.where(ok, t, torch.full_like(t, math.inf))
    return t.min(dim=-1).values


# ---------------------------------------------------------------------------------- scans
class ScanSimulator:
    """Ray casting plus sensor noise (see the module docstring for the model).

    Args:
        caster: a :class:`gbptorch.raycast.base.RayCaster`; its ``range_max`` is the sensor's
            ``range_max``.
        range_min: readings below this are reported as ``-inf`` (too close).
        sigma_hit: std (m) of the Gaussian noise on hits.
        p_short, lambda_short: probability and rate (1/m) of unexpected-obstacle readings.
        p_max: probability of a failure (max-range reading).
        p_rand: probability of a random reading uniform on ``[0, range_max)``.
        people: optional :class:`People` (or ``(K, 2)`` centres) used when ``simulate`` gets none.
        max_as_inf: emit max-range readings as ``+inf`` (REP 117, default) or as ``range_max``.

    Example:
        >>> import torch
        >>> from gbptorch.maps import office
        >>> from gbptorch.raycast import make_caster
        >>> from gbptorch.scans import beam_angles
        >>> from gbptorch.sim import ScanSimulator
        >>> caster = make_caster("exact", office(), range_max=10.0)
        >>> sim = ScanSimulator(caster, sigma_hit=0.02, p_max=0.01)
        >>> poses = torch.tensor([[2.5, 7.0, 0.3], [10.0, 7.0, 0.0]])  # (P, 3)
        >>> scan = sim.simulate(poses, beam_angles(61), torch.Generator().manual_seed(0))
        >>> scan.ranges.shape, scan.range_max  # ranges (P, B); failures and misses are +inf
        (torch.Size([2, 61]), 10.0)
    """

    def __init__(self, caster, range_min: float = 0.0, sigma_hit: float = 0.02, p_short: float = 0.0,
                 lambda_short: float = 1.0, p_max: float = 0.0, p_rand: float = 0.0,
                 people: Optional[Union[People, Tensor]] = None, max_as_inf: bool = True) -> None:
        probs = (p_short, p_max, p_rand)
        if any((not math.isfinite(p)) or p < 0 or p > 1 for p in probs) or sum(probs) > 1 + 1e-9:
            raise ValueError(f"p_short, p_max, p_rand must be in [0, 1] with sum <= 1, got {probs}")
        if not (sigma_hit >= 0 and math.isfinite(sigma_hit)):
            raise ValueError(f"sigma_hit must be finite and >= 0, got {sigma_hit}")
        if not lambda_short > 0:
            raise ValueError(f"lambda_short must be > 0, got {lambda_short}")
        self.caster = caster
        self.range_max = float(caster.range_max)
        if not 0 <= range_min < self.range_max:
            raise ValueError(f"need 0 <= range_min < range_max, got {range_min}, {self.range_max}")
        self.range_min = float(range_min)
        self.sigma_hit = float(sigma_hit)
        self.p_short, self.lambda_short = float(p_short), float(lambda_short)
        self.p_max, self.p_rand = float(p_max), float(p_rand)
        if people is not None and not isinstance(people, People):
            people = People(people)
        self.people = people
        self.max_as_inf = bool(max_as_inf)

    def __repr__(self) -> str:
        return (f"ScanSimulator(range_max={self.range_max}, range_min={self.range_min}, sigma_hit={self.sigma_hit}, "
                f"p_short={self.p_short}, lambda_short={self.lambda_short}, p_max={self.p_max}, "
                f"p_rand={self.p_rand}, people={None if self.people is None else self.people.num_people})")

    def expected_ranges(self, poses: Tensor, angles: Tensor, sensor_offset=None,
                        people: Optional[People] = None) -> Tensor:
        """Noise-free ranges ``(P, B)``: the cast range, shortened by people."""
        sensor = sensor_to_world(poses, sensor_offset)
        angles = angles.to(device=poses.device, dtype=poses.dtype)
        z = self.caster.cast(sensor, angles).to(poses.dtype)
        people = self.people if people is None else people
        if people is not None and not isinstance(people, People):
            people = People(people)
        if people is not None:
            if people.centres.dim() == 3 and people.centres.shape[0] != poses.shape[0]:
                raise ValueError(f"people centres (P, K, 2) {tuple(people.centres.shape)} do not match "
                                 f"poses {tuple(poses.shape)}")
            directions = sensor[:, 2:3] + angles[None, :]
            zp = ray_circle_ranges(sensor[:, :2], directions, people.centres, people.radius, people.solid)
            z = torch.minimum(z, zp.clamp(max=self.range_max))
        return z

    def simulate(self, poses: Tensor, angles: Tensor, generator: Optional[torch.Generator] = None,
                 sensor_offset=None, people: Optional[People] = None) -> LaserScan:
        """Simulated scans ``LaserScan`` with ``ranges (P, B)`` for robot poses ``(P, 3)``."""
        if poses.dim() != 2 or poses.shape[-1] != 3:
            raise ValueError(f"poses must be (P, 3), got {tuple(poses.shape)}")
        if angles.dim() != 1:
            raise ValueError(f"angles must be (B,), got {tuple(angles.shape)}")
        zstar = self.expected_ranges(poses, angles, sensor_offset, people)
        zmax = self.range_max
        dev = generator.device if generator is not None else poses.device
        shape, dt = zstar.shape, zstar.dtype

        def draw(fn):
            return fn(shape, generator=generator, device=dev, dtype=dt).to(zstar.device)

        choice, gauss, u_short, u_rand = draw(torch.rand), draw(torch.randn), draw(torch.rand), draw(torch.rand)
        no_return = zstar >= zmax
        hit = (zstar + self.sigma_hit * gauss).clamp(0.0, zmax)
        hit = torch.where(no_return, torch.full_like(hit, zmax), hit)
        lam = self.lambda_short
        short = -torch.log1p(-u_short * (-torch.expm1(-lam * zstar))) / lam
        short = torch.minimum(short, zstar)
        rand = u_rand * zmax
        c1 = self.p_short
        c2 = c1 + self.p_max
        c3 = c2 + self.p_rand
        z = torch.where(choice < c1, short,
                        torch.where(choice < c2, torch.full_like(hit, zmax),
                                    torch.where(choice < c3, rand, hit)))
        top = math.inf if self.max_as_inf else zmax
        z = torch.where(z >= zmax, torch.full_like(z, top), z)
        if self.range_min > 0:
            z = torch.where(z < self.range_min, torch.full_like(z, -math.inf), z)
        return LaserScan(z, angles.to(z), self.range_min, zmax)


# ---------------------------------------------------------------------------------- runs
@dataclass
class Trajectory:
    """A sequence of true robot poses ``(T, 3)``.

    :meth:`from_waypoints` follows waypoints ``(K, 2)`` in straight segments at ``step`` metres
    per time step (each segment split into equal steps no longer than ``step``), with the heading
    along the segment; at each corner the robot turns in place, the turn split into steps of at
    most ``turn_step`` radians. The first pose sits at the first waypoint facing the second.
    """

    poses: Tensor

    def __len__(self) -> int:
        return int(self.poses.shape[0])

    @classmethod
    def from_waypoints(cls, waypoints, step: float = 0.25, turn_step: float = math.radians(30.0),
                       dtype: torch.dtype = torch.float32) -> "Trajectory":
        wp = torch.as_tensor(waypoints, dtype=torch.float64).cpu()
        if wp.dim() != 2 or wp.shape[-1] != 2 or wp.shape[0] < 2:
            raise ValueError(f"waypoints must be (K >= 2, 2), got {tuple(wp.shape)}")
        if not (step > 0 and turn_step > 0):
            raise ValueError(f"step and turn_step must be positive, got {step}, {turn_step}")
        x, y = float(wp[0, 0]), float(wp[0, 1])
        heading = None
        out: list[tuple[float, float, float]] = []
        for k in range(1, wp.shape[0]):
            tx, ty = float(wp[k, 0]), float(wp[k, 1])
            length = math.hypot(tx - x, ty - y)
            if length < 1e-9:
                continue
            phi = math.atan2(ty - y, tx - x)
            if heading is None:
                heading = phi
                out.append((x, y, heading))
            else:
                turn = math.remainder(phi - heading, 2 * math.pi)
                n_turn = int(math.ceil(abs(turn) / turn_step - 1e-9))
                for i in range(1, n_turn + 1):
                    out.append((x, y, heading + turn * i / n_turn))
                heading = phi
            n = max(1, int(math.ceil(length / step - 1e-9)))
            for i in range(1, n + 1):
                out.append((x + (tx - x) * i / n, y + (ty - y) * i / n, heading))
            x, y = tx, ty
        if not out:
            raise ValueError("waypoints are all the same point")
        poses = torch.tensor(out, dtype=torch.float64)
        poses[:, 2] = wrap_angle(poses[:, 2])
        return cls(poses.to(dtype))


@dataclass
class SimulatedRun:
    """A synthetic run: ``true_poses (T, 3)`` in the map frame, noisy ``odometry (T, 3)`` in the
    odometry frame (starts at ``odometry[0]``, drifts), ``scans`` (``ranges (T, B)``)."""

    true_poses: Tensor
    odometry: Tensor
    scans: LaserScan
    grid: Optional[OccupancyGrid] = None
    waypoints: Optional[Tensor] = None
    motion_noise: tuple = field(default_factory=tuple)

    def __len__(self) -> int:
        return int(self.true_poses.shape[0])

    @property
    def angles(self) -> Tensor:
        return self.scans.angles

    def odometry_increments(self) -> Tensor:
        """``(T - 1, 3)`` relative odometry poses ``odometry[t-1]^-1 ⊕ odometry[t]``."""
        from gbptorch.geometry import relative

        return relative(self.odometry[:-1], self.odometry[1:])

    def true_increments(self) -> Tensor:
        """``(T - 1, 3)`` relative true poses."""
        from gbptorch.geometry import relative

        return relative(self.true_poses[:-1], self.true_poses[1:])


def simulate_run(grid: Optional[OccupancyGrid], waypoints, simulator: ScanSimulator, angles: Tensor,
                 step: float = 0.25, turn_step: float = math.radians(30.0),
                 motion_noise: Union[Sequence[float], OdometryMotionModel] = (0.0025, 0.0025, 0.0025, 0.0025),
                 generator: Optional[torch.Generator] = None, odom_start: Sequence[float] = (0.0, 0.0, 0.0),
                 people: Optional[People] = None, sensor_offset=None,
                 max_steps: Optional[int] = None) -> SimulatedRun:
    """Simulate a run along ``waypoints (K, 2)``.

    Args:
        grid: the map (kept on the run for plotting/checks; may be ``None``).
        waypoints: ``(K, 2)`` world points joined by collision-free straight segments.
        simulator: the :class:`ScanSimulator` (its caster's map is the world).
        angles: ``(B,)`` beam angles.
        step, turn_step: see :meth:`Trajectory.from_waypoints`.
        motion_noise: ``(alpha1..alpha4)`` or an :class:`OdometryMotionModel`: the noise that
            corrupts the *odometry* reading (the true poses follow the waypoints exactly).
        generator: seeds odometry noise first, then the scans.
        odom_start: the odometry reading at step 0 (its frame is not the map frame).
        people: optional :class:`People`; with velocities they move one step per time step.
        max_steps: truncate the run to this many poses.
    """
    traj = Trajectory.from_waypoints(waypoints, step, turn_step)
    true = traj.poses
    if max_steps is not None:
        true = true[:max_steps]
    motion = motion_noise if isinstance(motion_noise, OdometryMotionModel) else OdometryMotionModel(*motion_noise)
    device = angles.device
    true = true.to(device)
    t_len = true.shape[0]
    odom = torch.empty_like(true)
    odom[0] = torch.as_tensor(odom_start, dtype=true.dtype, device=device)
    for t in range(1, t_len):
        odom[t] = motion.sample(odom[t - 1:t], true[t - 1], true[t], generator)[0]
    people_t = None
    if people is None:
        people = simulator.people
    if people is not None:
        people_t = people.at(torch.arange(t_len, dtype=torch.float32))
    scans = simulator.simulate(true, angles, generator, sensor_offset=sensor_offset, people=people_t)
    return SimulatedRun(true, odom, scans, grid, torch.as_tensor(waypoints), tuple(motion.alphas))
