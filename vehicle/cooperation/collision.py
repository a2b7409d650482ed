"""Inter-vehicle collision avoidance, the pure core (thesis §1.4.2, §7.2; docs/model.md §Collision
avoidance): numpy only.

Where it sits: in the vehicle process, beside the consensus on γ (``vehicle/cooperation/consensus.py``).
Every tick :meth:`NeighbourPlans.receive` files the trajectory packets the channel delivered
(:class:`fleet.bus.messages.TrajectoryPacket`); at every outer-loop step ``vehicle/core.py`` asks
:meth:`NeighbourPlans.slots` for the OCP's separation parameters (``vehicle/control/separation.py``,
set by :meth:`vehicle.control.mpc.MPC.set_neighbours`) and, after the solve, :meth:`PlanTrigger.due`
whether the new plan must be broadcast (:meth:`NeighbourPlans.sent` files it as the neighbours will
see it).

- A plan p_0 … p_N of a neighbour, time-stamped t_0 on the control grid t_s, is read at time t as
  c(t) = the plan interpolated linearly at (t − t_0)/t_s, extrapolated past p_N with the last step's
  velocity (:func:`extrapolate`).
- Its uncertainty: age a = t_now − t_0; the separation kept is
  R(a) = min_separation_m + margin_m + disc_growth_mps·max(a − max_age_s, 0) (a disc that grows once the
  plan is older than ``max_age_s``); a plan older than ``forget_s`` is dropped. Before a neighbour's
  first packet its plan is its scenario start pose moving straight at its start speed, time-stamped 0
  (``priors``).
- Right of way as at sea (COLREGs rules 13–17 in the plane, :func:`classify`): from the two vehicles'
  tracks (position and velocity now, read off the plans *as broadcast*, the own one included, so that
  both vehicles of a pair decide from the same numbers), a pair is head-on (both keep clear, passing
  port to port), crossing (the one that has the other on its starboard side gives way, the other
  stands on), overtaking (the overtaker keeps clear, the overtaken stands on), in doubt (both keep
  clear) or without risk of collision. The pair is classified in one canonical order (by
  :func:`id_rank`), so both sides reach complementary roles from equal information; a role is latched
  from the first step the pair is within ``trigger_range_m`` until it is clear (:class:`Encounters`).
  A vehicle keeping clear keeps the neighbour's disc moved ``side_offset_m`` towards its own port side
  and grown by as much (it passes with the neighbour on its port side: to starboard in a head-on,
  astern of a crossing vehicle; R from the true centre on that side, R + 2·side_offset_m on the other);
  a vehicle standing on keeps R − margin_m/2 (rule 17: it still acts when the other does not).
- No deadlock (:class:`Encounters`): when every vehicle of an encounter cluster (the vehicles within
  2 R of each other, transitively, as the plans put them) has been slower than ``stall_fraction`` of
  its target's speed for ``stall_time_s`` with the same members, the cluster is ordered (by the number
  of members each must keep clear of by the rules, fewer first, then by :func:`id_rank`) and every
  vehicle stands on towards the members after it and yields (keeps clear with ``margin_m`` more)
  to those before it. Each break is an events.csv row (``vehicle/core.py`` hands the recorder an
  :class:`fleet.bus.messages.EncounterEvent` through the channel, as the packets' fates).
- The send trigger (event-triggered, as the γ packets (5.8)–(5.10)): a vehicle sends its plan when it
  differs from what its neighbours extrapolate from its last packet (the same :func:`extrapolate`) by
  more than ``trigger_threshold_m`` at any stage, or when a neighbour it holds a plan of is within
  ``trigger_range_m`` and its last packet is ``refresh_s`` old; the first plan always goes.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from fleet.bus.messages import DeliveredTrajectory, TrajectoryPacket
from fleet.model.angles import wrap_to_pi
from fleet.model.paths import Path, SpeedProfile
from fleet.scenario.collision import CollisionConfig


def extrapolate(plan_xy: np.ndarray, t0_s: float, ts_s: float, times_s: np.ndarray) -> np.ndarray:
    """Positions (len(times), 2) of a plan p_0 … p_N (rows, at t0 + i·ts) at ``times_s``: linear between
    its points, the first point before t0, the last step's velocity after t0 + N·ts."""
    plan = np.asarray(plan_xy, float).reshape(-1, 2)
    f = (np.asarray(times_s, float) - t0_s) / ts_s
    n = plan.shape[0] - 1
    if n == 0:
        return np.repeat(plan, f.size, axis=0)
    f = np.maximum(f, 0.0)
    i = np.minimum(np.floor(f).astype(int), n - 1)
    w = (f - i)[:, None]  # > 1 past the end: the last segment continued
    return plan[i] + w * (plan[i + 1] - plan[i])


# -- right of way ------------------------------------------------------------------------------------

TRACK_LOOKAHEAD_S = 1.0  # a track's velocity: (c(t + 1 s) − c(t)) / 1 s of its plan
SLOW_MPS = 0.1  # slower than this a vehicle is not under way: its course is its path's direction of travel
HEAD_ON_RAD = math.radians(22.5)  # head-on: each within this of the other's bow
ABAFT_RAD = math.radians(112.5)  # overtaking: coming up from more than 22.5° abaft the beam (rule 13)
DOUBT_RAD = math.radians(5.0)  # a bearing this close to a sector's edge is in doubt: both keep clear
RISK_TIME_S = 20.0  # risk of collision: closest approach within this time …
PASS_RAMP_S = (10.0, 4.0)  # the starboard offset grows from 0 at this time to the closest approach to full at this
ESCAPE_RAD = 2.0 * math.pi / 3.0  # a yielding vehicle at close range heads this far to starboard of the bearing
RELEASE_EXTRA_M = 5.0  # a latched role ends beyond trigger_range_m + this, or once the range opens past …
RELEASE_GAP_M = 2.0  # … R + side_offset_m + this, or once it has had no risk (closest approach ≥ R + side_offset_m
NO_RISK_S = 3.0  # + 1 m, and farther than R + side_offset_m now) for this long


class Role(IntEnum):
    """A vehicle's role towards one neighbour (telemetry ``role_<id>``, the viewer's labels)."""

    NONE = 0  # no risk of collision: the plain separation R
    GIVE_WAY = 1  # crossing, the other on its starboard side (rule 15): keep clear, pass astern
    STAND_ON = 2  # crossing with the other on its port side, or being overtaken (rule 17): R − margin/2
    HEAD_ON = 3  # reciprocal courses (rule 14): keep clear, pass port to port
    OVERTAKING = 4  # coming up from abaft the other's beam (rule 13): keep clear
    DOUBT = 5  # the geometry is within DOUBT_RAD of a sector's edge, or neither rule fits: both keep clear
    YIELD = 6  # a deadlock was broken and the other goes first: keep clear with margin_m more
    PRIORITY = 7  # a deadlock was broken and this vehicle goes first: the plain R, passing the others to starboard
    ACTS = 8  # a stand-on whose give-way is already within R (rule 17): keep clear

    @property
    def keeps_clear(self) -> bool:
        return self in _KEEP_CLEAR

    @property
    def stands_on(self) -> bool:
        return self is Role.STAND_ON


_KEEP_CLEAR = frozenset({Role.GIVE_WAY, Role.HEAD_ON, Role.OVERTAKING, Role.DOUBT, Role.YIELD, Role.ACTS})
# the roles whose reference moves to starboard (the symmetric encounters a short horizon would meet by braking,
# and the overtaker, which would follow): a vehicle giving way in a crossing passes astern by its rows alone
_PASSING = frozenset({Role.HEAD_ON, Role.OVERTAKING, Role.DOUBT, Role.YIELD, Role.ACTS, Role.PRIORITY})


def id_rank(vid: str) -> int:
    """A vehicle's deterministic rank (the first 8 bytes of SHA-256 of its id): the canonical order of a
    pair, and the last tie-break of a deadlock (the same in every process, unlike Python's ``hash``)."""
    return int.from_bytes(hashlib.sha256(vid.encode()).digest()[:8], "big")


@dataclass(frozen=True)
class Track:
    """A vehicle as a neighbour sees it now: position [m], velocity [m/s] and course χ [rad] (of the
    velocity; of its path's direction of travel when slower than ``SLOW_MPS``)."""

    xy: np.ndarray
    vel: np.ndarray
    course: float
    slow: bool

    @property
    def speed(self) -> float:
        return float(np.hypot(*self.vel))


def relative_bearing(a: Track, b: Track) -> float:
    """The bearing of b from a relative to a's course, positive to starboard, in [−π, π] [rad]."""
    d = b.xy - a.xy
    return float(wrap_to_pi(a.course - math.atan2(d[1], d[0])))


def closest_approach(a: Track, b: Track, horizon_s: float = RISK_TIME_S) -> tuple[float, float]:
    """(t_cpa, d_cpa): the time (clipped to [0, horizon_s]) and distance of the closest approach of the
    two tracks held straight."""
    d = b.xy - a.xy
    v = b.vel - a.vel
    vv = float(v @ v)
    t = 0.0 if vv < 1e-12 else min(max(-float(d @ v) / vv, 0.0), horizon_s)
    return t, float(np.hypot(*(d + v * t)))


def classify(a: Track, b: Track, *, risk_m: float) -> tuple[Role, Role]:
    """The roles of a pair (a's, b's) by COLREGs rules 13–17 in the plane; equal inputs, equal roles.

    No risk of collision (closest approach of the straight tracks ≥ ``risk_m`` within RISK_TIME_S):
    (NONE, NONE). A vehicle not under way is kept clear of by the other (both: DOUBT). Overtaking: the
    vehicle more than 22.5° abaft the other's beam (|β| > 112.5° seen from the other) while the other is
    forward of its own beam overtakes. Head-on: each within 22.5° of the other's bow. Crossing: the one
    with the other on its starboard side gives way, the other (which has it on its port side) stands on.
    A stand-on is only ever assigned when every bearing that decides it is DOUBT_RAD inside its sector:
    otherwise, and where no rule fits (both on each other's starboard bow, or both abaft), both keep
    clear (rule 14(c): in doubt, assume head-on) — so two vehicles whose information differs by less
    than that never both stand on."""
    _, d_cpa = closest_approach(a, b)
    if d_cpa >= risk_m:
        return Role.NONE, Role.NONE
    if a.slow or b.slow:
        if a.slow and b.slow:
            return Role.DOUBT, Role.DOUBT
        return (Role.STAND_ON, Role.GIVE_WAY) if a.slow else (Role.GIVE_WAY, Role.STAND_ON)
    bab, bba = relative_bearing(a, b), relative_bearing(b, a)
    fa, fb = abs(bab), abs(bba)
    # overtaking: one comes up from abaft the other's beam while the other is ahead of its own beam
    if fb > ABAFT_RAD and fa < math.pi / 2:
        return (Role.OVERTAKING, Role.STAND_ON) if fb > ABAFT_RAD + DOUBT_RAD and fa < math.pi / 2 - DOUBT_RAD \
            else (Role.DOUBT, Role.DOUBT)
    if fa > ABAFT_RAD and fb < math.pi / 2:
        return (Role.STAND_ON, Role.OVERTAKING) if fa > ABAFT_RAD + DOUBT_RAD and fb < math.pi / 2 - DOUBT_RAD \
            else (Role.DOUBT, Role.DOUBT)
    if fa < HEAD_ON_RAD and fb < HEAD_ON_RAD:
        return Role.HEAD_ON, Role.HEAD_ON
    in_doubt = fa < HEAD_ON_RAD + DOUBT_RAD and fb < HEAD_ON_RAD + DOUBT_RAD

    def clearly(beta: float, sign: float) -> bool:  # inside (0, 112.5°) to this side by the doubt band
        return DOUBT_RAD <= sign * beta <= ABAFT_RAD - DOUBT_RAD

    if bab > 0 and bba < 0:  # b on a's starboard side, a on b's port side: a gives way
        return (Role.GIVE_WAY, Role.STAND_ON) if clearly(bab, 1.0) and clearly(bba, -1.0) and not in_doubt \
            else (Role.DOUBT, Role.DOUBT)
    if bba > 0 and bab < 0:
        return (Role.STAND_ON, Role.GIVE_WAY) if clearly(bba, 1.0) and clearly(bab, -1.0) and not in_doubt \
            else (Role.DOUBT, Role.DOUBT)
    return Role.DOUBT, Role.DOUBT


def pair_roles(vid_a: str, a: Track, vid_b: str, b: Track, *, risk_m: float) -> tuple[Role, Role]:
    """:func:`classify` in the pair's canonical order (the lower :func:`id_rank` first), so that the two
    vehicles of a pair evaluate the very same expression; returns (a's role, b's role)."""
    if (id_rank(vid_a), vid_a) <= (id_rank(vid_b), vid_b):
        return classify(a, b, risk_m=risk_m)
    rb, ra = classify(b, a, risk_m=risk_m)
    return ra, rb


@dataclass
class HeldPlan:
    src: str
    t0_s: float
    plan_xy: np.ndarray  # (N+1, 2)
    received_s: float
    prior: bool = False  # from the scenario's start pose, not a packet: any packet replaces it


@dataclass
class Deadlock:
    """A broken deadlock as this vehicle holds it: the cluster's order (first goes first) and when."""

    order: tuple[str, ...]
    t_s: float


class Encounters:
    """The roles a vehicle holds towards its neighbours, latched per pair, and the deadlock breaker.

    ``profiles`` maps every vehicle to its (path, speed assignment): every process reads the scenario,
    so a slow vehicle's course is its path's direction of travel and a vehicle's target speed is known
    to all (the stall test)."""

    def __init__(self, cfg: CollisionConfig, *, vid: str, profiles: Mapping[str, tuple[Path, SpeedProfile]],
                 gamma0: Mapping[str, float] | None = None) -> None:
        self.cfg, self.vid = cfg, vid
        self.profiles = dict(profiles)
        self._gamma = dict(gamma0 or {})  # the branch of each vehicle's path parameter (closest_gamma's guess)
        self.r_keep = cfg.min_separation_m + cfg.margin_m  # R at age 0
        self.risk_m = self.r_keep + cfg.side_offset_m  # a closest approach nearer than this is a risk of collision
        self.cluster_m = 2.0 * self.r_keep  # the reach of an encounter cluster (the stall test)
        self.latched: dict[str, Role] = {}
        self.overrides: dict[str, Role] = {}  # a broken deadlock's roles (they replace the latched ones)
        self.deadlock: Deadlock | None = None
        self.breaks = 0  # deadlocks this vehicle broke
        self.broke_now = False  # … at the last update
        self._stall: tuple[frozenset[str], float] | None = None  # the stalled cluster and since when
        self._breaks_of: dict[frozenset[str], int] = {}  # breaks of each cluster so far
        self._no_risk_since: dict[str, float] = {}  # a latched pair without risk of collision since
        self._side: dict[str, float] = {}  # the side an overtaker passes on (+1 port, −1 starboard), once chosen

    # -- the numbers of one vehicle ------------------------------------------------------------------
    def _path_gamma(self, vid: str, xy: np.ndarray) -> float | None:
        prof = self.profiles.get(vid)
        if prof is None:
            return None
        g = float(prof[0].closest_gamma(xy, self._gamma.get(vid, 0.0)))
        self._gamma[vid] = g
        return g

    def path_course(self, vid: str, xy: np.ndarray) -> float | None:
        """The direction of travel of ``vid``'s path at the point nearest ``xy`` [rad] (None: unknown)."""
        g = self._path_gamma(vid, xy)
        if g is None:
            return None
        path, speed = self.profiles[vid]
        dx, dy = (float(v) for v in path.dp(g))
        sign = -1.0 if float(speed.gamma_dot(path, g)) < 0 else 1.0
        return math.atan2(sign * dy, sign * dx)

    def target_speed_mps(self, vid: str, xy: np.ndarray) -> float:
        """|speed of ``vid``'s target| at its path's point nearest ``xy`` [m/s] (nan: unknown)."""
        g = self._path_gamma(vid, xy)
        if g is None:
            return math.nan
        path, speed = self.profiles[vid]
        return abs(float(speed.speed_mps(path, g)))

    def track(self, vid: str, plan_xy: np.ndarray, t0_s: float, ts_s: float, t_s: float) -> Track:
        """``vid``'s track at ``t_s`` from a plan (its position, its velocity over TRACK_LOOKAHEAD_S)."""
        c = extrapolate(plan_xy, t0_s, ts_s, np.array([t_s, t_s + TRACK_LOOKAHEAD_S]))
        vel = (c[1] - c[0]) / TRACK_LOOKAHEAD_S
        slow = float(np.hypot(*vel)) < SLOW_MPS
        course = math.atan2(vel[1], vel[0])
        if slow:
            pc = self.path_course(vid, c[0])
            course = course if pc is None else pc
        return Track(xy=c[0], vel=vel, course=course, slow=slow)

    # -- one step ------------------------------------------------------------------------------------
    def _clear(self, own: Track, other: Track, r_m: float) -> bool:
        """The pair is past its encounter: out of range, or the range opening beyond R + 1 m."""
        d = other.xy - own.xy
        dist = float(np.hypot(*d))
        opening = float(d @ (other.vel - own.vel)) > 0.0
        return dist > self.cfg.trigger_range_m + RELEASE_EXTRA_M or (opening and dist > r_m + RELEASE_GAP_M)

    def update(self, t_s: float, own: Track, others: Mapping[str, Track]) -> dict[str, Role]:
        """The roles towards every neighbour in ``others`` at ``t_s`` (latched, and a broken deadlock's)."""
        r_clear = self.r_keep + self.cfg.side_offset_m
        roles: dict[str, Role] = {}
        for src in sorted(others):
            tr = others[src]
            past = self._clear(own, tr, r_clear)
            if src in self.latched and not past:  # no risk any more for NO_RISK_S (side by side, diverging): past
                _, d_cpa = closest_approach(own, tr)
                if d_cpa < self.risk_m + 1.0 or float(np.hypot(*(tr.xy - own.xy))) <= r_clear:
                    self._no_risk_since.pop(src, None)
                elif t_s - self._no_risk_since.setdefault(src, t_s) >= NO_RISK_S - 1e-9:
                    past = True
            if src in self.latched and past:
                del self.latched[src]
                self._no_risk_since.pop(src, None)
                self._side.pop(src, None)
            if src in self.overrides and (self._clear(own, tr, r_clear + self.cfg.margin_m)
                                          or float(np.hypot(*(tr.xy - own.xy))) > self.cluster_m):
                del self.overrides[src]  # the broken deadlock's order holds while the two are within its reach
            if src in self.latched:
                if self.latched[src] is Role.STAND_ON and np.hypot(*(tr.xy - own.xy)) < self.r_keep:
                    self.latched[src] = Role.ACTS  # rule 17: the give-way did not keep clear
                roles[src] = self.latched[src]
            elif past:  # a pair past its encounter has no role (and gets none latched) until it closes again
                roles[src] = Role.NONE
            else:
                role = pair_roles(self.vid, own, src, tr, risk_m=self.risk_m)[0]
                if role is not Role.NONE and float(np.hypot(*(tr.xy - own.xy))) <= self.cfg.trigger_range_m:
                    self.latched[src] = role
                roles[src] = role
        for src in [s for s in self.latched if s not in others]:  # a plan forgotten: the encounter too
            del self.latched[src]
            self._side.pop(src, None)
        for src in [s for s in self.overrides if s not in others]:
            del self.overrides[src]
        self._watch_stall(t_s, own, others)
        roles.update({src: r for src, r in self.overrides.items() if src in roles})
        return roles

    def lateral_of(self, xy: np.ndarray) -> float | None:
        """The signed distance of a point from the own path, + to the port side of travel [m] (None:
        the own path unknown)."""
        prof = self.profiles.get(self.vid)
        if prof is None:
            return None
        path, speed = prof
        g = float(path.closest_gamma(xy, self._gamma.get(self.vid, 0.0)))
        px, py = (float(v) for v in path.p(g))
        dx, dy = (float(v) for v in path.dp(g))
        sign = -1.0 if float(speed.gamma_dot(path, g)) < 0 else 1.0
        return sign * ((xy[1] - py) * dx - (xy[0] - px) * dy) / math.hypot(dx, dy)

    def lateral_offset_m(self, own: Track, others: Mapping[str, Track], roles: Mapping[str, Role]) -> float:
        """The reference's lateral offset λ [m, + to port of travel] for the roles held: the largest to
        starboard if any role asks for starboard (the rules' side), else the largest to port.

        Towards a neighbour met head-on, yielded to, or in doubt (or stood on while acting, rule 17) on
        courses more than 90° apart: ``pass_offset_m`` (plus ``margin_m`` when yielding) to starboard,
        whatever the neighbour does (both sides of a symmetric encounter move alike: a roundabout of four
        arrivals, every one to its starboard; on closer courses the same move would carry both the same
        way). Overtaking: what puts the own reference R + ``side_offset_m`` beside the overtaken, on the
        side of the own path away from it (starboard when it is on the path; none when it is that far
        off already). In a crossing none (the give-way passes astern by its rows). Each ramped in by the
        time to the closest approach: 0 at PASS_RAMP_S[0] or more, full at PASS_RAMP_S[1] or less."""
        far, near = PASS_RAMP_S
        offsets: list[float] = []
        for src, role in roles.items():
            if role not in _PASSING or src not in others:
                continue
            if role in (Role.DOUBT, Role.ACTS) and abs(wrap_to_pi(own.course - others[src].course)) < math.pi / 2 \
                    and not others[src].slow:
                continue  # in doubt on courses less than 90° apart, moving both to starboard would not part them
            if role is Role.OVERTAKING:
                clear = self.r_keep + self.cfg.side_offset_m
                l_o = self.lateral_of(others[src].xy)
                l_o = 0.0 if l_o is None else l_o
                # the side, chosen once per encounter: the overtaken to starboard of the path, pass it to port
                side = self._side.setdefault(src, 1.0 if l_o < -0.1 else -1.0)
                lam = side * min(max(clear + side * l_o, 0.0), clear)
            else:
                lam = -(self.cfg.pass_offset_m + (self.cfg.margin_m if role is Role.YIELD else 0.0))
            t_cpa, _ = closest_approach(own, others[src])
            offsets.append(lam * min(max((far - t_cpa) / (far - near), 0.0), 1.0))
        starboard = [lam for lam in offsets if lam < 0.0]
        return min(starboard) if starboard else max(offsets, default=0.0)

    def escape_heading_rad(self, own: Track, others: Mapping[str, Track], roles: Mapping[str, Role]) -> float:
        """φ, the turn of the heading reference of a vehicle blocked at close range: one that yields to a
        priority vehicle, or that is itself stalled (slower than ``stall_fraction`` of its target's speed)
        beside one it keeps clear of, within R + ``margin_m`` + ``side_offset_m``: towards ESCAPE_RAD to
        starboard of the bearing of the nearest such (away from it and aside), relative to the own path's
        direction of travel; 0 otherwise. At a standstill nose to nose a 2 s horizon sees no gain in
        moving (every first move closes the range); the heading cost turns it in place first."""
        reach = self.r_keep + self.cfg.margin_m + self.cfg.side_offset_m
        stalled = self._stalled(self.vid, own)
        near = [(float(np.hypot(*(others[s].xy - own.xy))), s) for s, r in roles.items()
                if s in others and (r is Role.YIELD or (stalled and r.keeps_clear))]
        near = [(d, s) for d, s in near if d < reach]
        if not near:
            return 0.0
        _, src = min(near)
        d = others[src].xy - own.xy
        chi = math.atan2(d[1], d[0]) - ESCAPE_RAD
        pc = self.path_course(self.vid, own.xy)
        return float(wrap_to_pi(chi - (own.course if pc is None else pc)))

    def cluster(self, own: Track, others: Mapping[str, Track]) -> frozenset[str]:
        """The stalled cluster of this vehicle: the vehicles slower than ``stall_fraction`` of their
        targets' speeds within 2 R (at age 0) of it or of another member, transitively, as the tracks put
        them now (itself included whatever its speed)."""
        pos = {self.vid: own.xy, **{s: t.xy for s, t in others.items() if self._stalled(s, t)}}
        reach = self.cluster_m
        members, frontier = {self.vid}, [self.vid]
        while frontier:
            a = frontier.pop()
            for b, xy in pos.items():
                if b not in members and float(np.hypot(*(xy - pos[a]))) < reach:
                    members.add(b)
                    frontier.append(b)
        return frozenset(members)

    def _watch_stall(self, t_s: float, own: Track, others: Mapping[str, Track]) -> None:
        """Detect no progress (every member of the cluster slower than ``stall_fraction`` of its
        target's speed for ``stall_time_s``, the members unchanged) and break it."""
        self.broke_now = False
        members = self.cluster(own, others)
        tracks = {self.vid: own, **others}
        stalled = len(members) > 1 and self._stalled(self.vid, own)
        if not stalled:
            self._stall = None
            return
        if self._stall is None:  # the members may change while it lasts (one leaves, one joins): one stall
            self._stall = (members, t_s)
            return
        if t_s - self._stall[1] < self.cfg.stall_time_s - 1e-9:
            return
        order = self.priority(sorted(members), tracks)
        again = self._breaks_of.get(members, 0)  # the same cluster still stalled: the next one goes first
        self._breaks_of[members] = again + 1
        order = order[again % len(order):] + order[:again % len(order)]
        me = order.index(self.vid)
        for j, src in enumerate(order):
            if src != self.vid:
                self.overrides[src] = Role.PRIORITY if me < j else Role.YIELD
        self.deadlock = Deadlock(order=tuple(order), t_s=t_s)
        self.breaks += 1
        self.broke_now = True
        self._stall = (members, t_s)  # a cluster still stalled after another stall_time_s is broken again

    def _stalled(self, vid: str, tr: Track) -> bool:
        return tr.speed < self.cfg.stall_fraction * self.target_speed_mps(vid, tr.xy)

    def priority(self, members: Sequence[str], tracks: Mapping[str, Track]) -> list[str]:
        """The order of a stalled cluster: by the number of members each must keep clear of by the rules
        (classified on the courses of their paths, the vehicles being at a standstill), fewer first, then
        by :func:`id_rank` — a function of the tracks alone, so every member orders it alike."""
        intended = {}
        for m in members:
            tr = tracks[m]
            pc = self.path_course(m, tr.xy)
            course = tr.course if pc is None else pc
            intended[m] = Track(xy=tr.xy, vel=np.array([math.cos(course), math.sin(course)]), course=course,
                                slow=False)
        keep = dict.fromkeys(members, 0)
        for i, a in enumerate(members):
            for b in members[i + 1:]:
                ra, rb = pair_roles(a, intended[a], b, intended[b], risk_m=math.inf)
                keep[a] += ra.keeps_clear
                keep[b] += rb.keeps_clear
        return sorted(members, key=lambda m: (keep[m], id_rank(m), m))


def shaped_slot(role: Role, centres: np.ndarray, radius: np.ndarray, port: np.ndarray, ahead: np.ndarray | None,
                cfg: CollisionConfig) -> tuple[np.ndarray, np.ndarray]:
    """A neighbour slot's (centres (N, 2), radii (N,)) as the role has it. Keeping clear in a crossing
    (GIVE_WAY, ``ahead`` the unit vector of the stand-on's velocity): the disc moved ``give_way_ahead_m``
    ahead of the stand-on and grown by as much — R astern of it, R + 2·give_way_ahead_m ahead (rule 15:
    do not cross ahead); keeping clear otherwise (or of a stand-on not under way): the disc moved
    ``side_offset_m`` towards the own port side (unit vector ``port``) and grown by as much, plus
    ``margin_m`` when yielding after a deadlock — R with the neighbour on the own port side, R +
    2·side_offset_m the other way; standing on, R − margin_m/2; no role, R."""
    if role is Role.GIVE_WAY and ahead is not None:
        d = cfg.give_way_ahead_m
        return centres + d * ahead, radius + d
    if role.keeps_clear:
        d = cfg.side_offset_m
        extra = cfg.margin_m if role is Role.YIELD else 0.0
        return centres + d * port, radius + d + extra
    if role.stands_on:
        return centres, radius - 0.5 * cfg.margin_m
    return centres, radius


class NeighbourPlans:
    """The neighbour plans a vehicle holds (the newest per neighbour, by t_0), its own plan as the
    neighbours hold it, the roles (:class:`Encounters`) and the OCP's slots."""

    def __init__(self, cfg: CollisionConfig, *, vid: str, control_step_s: float, horizon: int,
                 ids: Sequence[str] = (), priors: dict[str, tuple[float, float, float, float]] | None = None,
                 profiles: Mapping[str, tuple[Path, SpeedProfile]] | None = None,
                 gamma0: Mapping[str, float] | None = None) -> None:
        self.cfg, self.vid = cfg, vid
        self.ids = tuple(ids)
        self.ts = float(control_step_s)
        self.horizon = int(horizon)
        self.plans: dict[str, HeldPlan] = {}
        self.own: HeldPlan | None = None  # the own last packet (or prior), as the neighbours decode it
        # before its first packet, a neighbour is where the scenario starts it, (x, y, ψ, u) at t = 0,
        # moving straight at its start speed: every process reads the scenario (mission knowledge, no
        # message), and at a bunched start the first packets come one delay late, or not at all
        for src, (x, y, psi, u) in sorted((priors or {}).items()):
            k = self.ts * np.arange(self.horizon + 1)
            plan = np.c_[x + u * math.cos(psi) * k, y + u * math.sin(psi) * k]
            held = HeldPlan(src, 0.0, plan, 0.0, prior=True)
            if src != vid:
                self.plans[src] = held
            else:
                self.own = held
        self.encounters = Encounters(cfg, vid=vid, profiles=profiles or {}, gamma0=gamma0)
        self.roles: dict[str, Role] = {}  # the roles of the last slots()
        self.lateral_m = 0.0  # … and the reference's lateral offset λ (< 0: to starboard)
        self.relaxed = 0  # … and the slots whose disc held the own position (shrunk to the present distance)
        self.heading_rad = 0.0  # … and the escape heading φ of a yielding vehicle
        self.received = 0
        self.stale = 0  # packets older than the plan held (reordered or duplicated)

    def receive(self, t_s: float, delivered: Iterable[DeliveredTrajectory]) -> None:
        for d in delivered:
            p: TrajectoryPacket = d.packet
            if p.src == self.vid:
                continue
            self.received += 1
            held = self.plans.get(p.src)
            if held is not None and held.t0_s >= p.t_s and not held.prior:
                self.stale += 1
                continue
            self.plans[p.src] = HeldPlan(p.src, float(p.t_s), np.array(p.positions(), float), float(t_s))

    def forget_old(self, t_s: float) -> None:
        for src in [s for s, h in self.plans.items() if t_s - h.t0_s > self.cfg.forget_s]:
            del self.plans[src]

    def positions_at(self, src: str, times_s: np.ndarray) -> np.ndarray:
        h = self.plans[src]
        return extrapolate(h.plan_xy, h.t0_s, self.ts, times_s)

    def sent(self, packet: TrajectoryPacket) -> None:
        """The own packet just broadcast, as the neighbours decode it (the own track of the rules)."""
        self.own = HeldPlan(self.vid, float(packet.t_s), np.array(packet.positions(), float), float(packet.t_s))

    def tracks(self, t_s: float, own_xy: Sequence[float]) -> tuple[Track, dict[str, Track]]:
        """The own track (from the own last packet; before it, from ``own_xy`` at rest) and every
        neighbour's, at ``t_s``."""
        enc = self.encounters
        if self.own is not None:
            own = enc.track(self.vid, self.own.plan_xy, self.own.t0_s, self.ts, t_s)
        else:
            xy = np.asarray(own_xy, float)[:2]
            own = enc.track(self.vid, xy[None, :], t_s, self.ts, t_s)
        others = {src: enc.track(src, h.plan_xy, h.t0_s, self.ts, t_s) for src, h in sorted(self.plans.items())}
        return own, others

    def port_normal(self, own: Track) -> np.ndarray:
        """The unit vector to the own port side of the own path's direction of travel at the own position
        (of the own course where the path is unknown): where a keeping-clear vehicle moves the discs."""
        pc = self.encounters.path_course(self.vid, own.xy)
        chi = own.course if pc is None else pc
        return np.array([-math.sin(chi), math.cos(chi)])

    def slots(self, t_s: float, own_xy: Sequence[float]) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """The OCP's separation parameters at t_s: centres (M, N, 2) c_j,k at t_s + k·t_s (k = 1 … N) and
        radii (M, N) R_j (0: slot off), the nearest ``max_neighbours`` neighbours (to ``own_xy`` now)
        first, ties by id, each shaped by its role (:func:`shaped_slot`) and, where the own position ``own_xy``
        is already inside it, shrunk to the present distance (``relaxed``); and the ids in the slots.
        The roles towards every neighbour held are in ``roles``."""
        self.forget_old(t_s)
        m, n = self.cfg.max_neighbours, self.horizon
        centres = np.zeros((m, n, 2))
        radii = np.zeros((m, n))
        times = t_s + self.ts * np.arange(1, n + 1)
        now = np.asarray(own_xy, float)[:2]
        own, others = self.tracks(t_s, own_xy)
        self.roles = self.encounters.update(t_s, own, others)
        self.lateral_m = self.encounters.lateral_offset_m(own, others, self.roles)
        self.heading_rad = self.encounters.escape_heading_rad(own, others, self.roles)
        port = self.port_normal(own)
        ranked = []
        for src in sorted(self.plans):
            c_now = self.positions_at(src, np.array([t_s]))[0]
            ranked.append((float(np.hypot(*(c_now - now))), src))
        ranked.sort()
        used = [src for _, src in ranked[:m]]
        self.relaxed = 0
        for j, src in enumerate(used):
            r = np.full(n, self.cfg.radius_m(t_s - self.plans[src].t0_s))
            tr = others[src]
            ahead = None if tr.slow else tr.vel / tr.speed
            shaped = shaped_slot(self.roles.get(src, Role.NONE), np.vstack([tr.xy, self.positions_at(src, times)]),
                                 np.r_[r[0], r], port, ahead, self.cfg)
            centres[j], radii[j] = shaped[0][1:], shaped[1][1:]
            # already inside the disc (a bunched start, a neighbour that cut in): the disc shrinks to the present
            # distance, so that the plan may move away, or along, but not deeper (as the obstacles' relaxation)
            depth = float(np.hypot(*(now - shaped[0][0])))
            if depth < shaped[1][0]:
                radii[j] = np.minimum(radii[j], depth)
                self.relaxed += 1
        return centres, radii, used

    @property
    def in_encounter(self) -> bool:
        """A role is held towards some neighbour (at the last :meth:`slots`): a risk of collision."""
        return any(r is not Role.NONE for r in self.roles.values())

    def nearest_m(self, t_s: float, own_xy: Sequence[float]) -> float:
        """Distance to the nearest neighbour as its held plan puts it now (inf: none held)."""
        now = np.asarray(own_xy, float)[:2]
        return min((float(np.hypot(*(self.positions_at(s, np.array([t_s]))[0] - now))) for s in self.plans),
                   default=math.inf)


class PlanTrigger:
    """When to broadcast the own plan (module docstring); counts what was sent."""

    def __init__(self, cfg: CollisionConfig, *, control_step_s: float) -> None:
        self.cfg = cfg
        self.ts = float(control_step_s)
        self.last: TrajectoryPacket | None = None
        self.last_plan: np.ndarray | None = None  # the last packet as the neighbours decode it
        self.sent = 0
        self.bytes_sent = 0
        self.seq = 0

    def deviation_m(self, t_s: float, plan_xy: np.ndarray) -> float:
        """max_k |p_k − ĉ(t_s + k t_s)|, ĉ the extrapolation of the last packet (inf before the first)."""
        if self.last is None:
            return math.inf
        plan = np.asarray(plan_xy, float).reshape(-1, 2)
        times = t_s + self.ts * np.arange(plan.shape[0])
        guess = extrapolate(self.last_plan, self.last.t_s, self.ts, times)
        return float(np.max(np.hypot(*(plan - guess).T)))

    def due(self, t_s: float, plan_xy: np.ndarray, nearest_m: float) -> bool:
        if self.deviation_m(t_s, plan_xy) > self.cfg.trigger_threshold_m:
            return True
        return nearest_m <= self.cfg.trigger_range_m and t_s - self.last.t_s >= self.cfg.refresh_s - 1e-9

    def make(self, vid: str, t_s: float, plan_xy: np.ndarray, dsts: tuple[str, ...], sender_index: int
             ) -> TrajectoryPacket:
        """The packet of this plan (counted as sent)."""
        self.seq += 1
        pkt = TrajectoryPacket.from_plan(vid, self.seq, t_s, plan_xy, dsts)
        self.last, self.last_plan = pkt, np.array(pkt.positions(), float)
        self.sent += 1
        self.bytes_sent += len(pkt.frame(sender_index))
        return pkt
