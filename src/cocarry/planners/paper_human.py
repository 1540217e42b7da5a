"""``paper-human``: a simulated person whose intent comes from the paper authors' model of real
people (:mod:`cocarry.models.paper`), not from rules this repository wrote; the one rule it adds
is that a person looks where it is going (``sight``).

Every ``replan_s`` the person samples one future of the table from the paper's VRNN given the
table's history as it perceived it: the team motion that real pairs produced from such a state.
It then pushes its own end so that the table follows that future, through a person's motor
layer:

- **perception**: it sees the table's pose and velocity ``delay`` seconds late (its reaction
  delay), and knows it: it aims at the future pose ``delay + lookahead_s`` after the perceived
  one;
- **intent**: one sample per update, its latent draws scaled by ``temperature`` and correlated
  along the horizon (AR(1), ``CORRELATION``: a person holds one intent for a while rather than
  re-deciding every step); between updates it keeps following the last one;
- **sight**: a person sees the room. The sampled future *goes* when, carried at the heading
  the person holds, it touches no obstacle or wall before the goal and reaches the goal or ends
  nearer to it. One that does not go is bent: sideways (along its course's normal, growing
  until its first contact and held after it) by the smallest of ``BENDS`` that goes, or aimed
  at the goal at its end when that is the smaller change, the side of its last bend first
  (a coin the first time); if none goes, the smallest that is merely clear, else the one whose
  first contact comes latest. It never prefers a future for being quicker or shorter. Why: the
  model's own futures barely spread (16 draws from one state end within 3-22 px of each other,
  26-59 px at eight times its noise), so a person cannot choose among them, and they drift into
  the first obstacle ahead or along the top wall past the goal; blind
  (``sight=false``) its pairs succeed 10 of 40 times on the model's own training maps, with
  sight 38 (seed 3, ``docs/experiments.md``);
- **push**: the force that keeps the table at the velocity that reaches the aimed-at position
  in ``delay + lookahead_s`` (its ``effort`` share of the damping, the table's internal model),
  capped at ``MAX_SPEED``, plus feedback (``gain``) on the velocity error, and a sideways push
  at its end that keeps the table at its starting heading (``turn_gain``). The future's heading
  is not followed: the model's d cos / d sin forecasts, the terms its loss weighs least, turn
  the table by radians within a second where people hold it nearly level;
- **motor noise**: the hand follows the intended force with a lag (``motor_tau``) plus
  band-limited tremor (an Ornstein-Uhlenbeck process, SD ``noise``, corner ``noise_hz``); the
  stick saturates at the unit disk;
- **hesitation**: a reaction time before the first push (``start_latency``), and idle spells
  (rate ``hesitation_rate`` per second, mean length ``hesitation_s``) in which the hand lets go.

The motor traits are drawn from the same distributions as ``sim-human``'s people
(:func:`~cocarry.partners.person.draw_traits`); the model-specific ones from
:func:`draw_paper_traits`. Traits come from ``traits_seed`` when given (the same person in every
run), otherwise from the factory's ``rng`` (a stranger); either way the episode's randomness
comes from ``rng``. The person reads only the protocol's observation: never its partner's
force, never a partner's plan.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from cocarry.models.checkpoint import load_model
from cocarry.models.motion import MotionModel
from cocarry.partners.person import draw_traits
from cocarry.sim.angles import wrap_to_pi
from cocarry.sim.geometry import NONE, SUCCESS, classify
from cocarry.sim.params import DEFAULT_PARAMS
from cocarry.sim.scenario import Scenario

CORRELATION = 0.9  # AR(1) rho of the latent draws along a sampled future (a held intent)
HORIZON_S = 3.0  # length of each sampled future (s), the planner's horizon
MAX_SPEED = 65.0  # px/s: the fastest table motion a person asks for (the team tops out near 50)
BENDS = (15.0, 30.0, 45.0, 60.0, 90.0, 120.0)  # px: the sideways bends it tries, smallest first
GOES, CLEAR, BLOCKED = 2, 1, 0  # what a person sees of a future (PaperHuman._verdict)
_MODELS: dict[str, MotionModel] = {}


@dataclass(frozen=True)
class PaperHumanTraits:
    """Who the person is. Units in brackets."""

    delay: float  # reaction delay of its perception [s]
    replan_s: float  # how often it samples a new future [s]
    lookahead_s: float  # how far along the future it aims [s]
    temperature: float  # scale of the model's latent noise: its whims [1 = the model's own]
    effort: float  # share of the damping force it pushes itself [0.5 = half]
    gain: float  # feedback on velocity error [action per 50 px/s]
    turn_gain: float  # heading error -> asked turn rate [1/s]
    noise: float  # tremor SD [action units]
    noise_hz: float  # tremor corner frequency [Hz]
    motor_tau: float  # hand lag [s]
    hesitation_rate: float  # idle spells per second [1/s]
    hesitation_s: float  # mean idle-spell length [s]
    start_latency: float  # mean reaction time before the first push [s]

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def draw_paper_traits(rng: np.random.Generator) -> PaperHumanTraits:
    """One person: the motor traits as ``sim-human`` draws them, then its own (ranges: a
    person updates its expectation a few times a second and looks about a second ahead)."""
    base = draw_traits(rng)
    return PaperHumanTraits(
        delay=base.delay,
        replan_s=float(rng.uniform(0.2, 0.5)),
        lookahead_s=float(rng.uniform(0.7, 1.2)),
        temperature=float(rng.uniform(0.8, 1.5)),
        effort=base.effort,
        gain=base.gain,
        turn_gain=base.turn_gain,
        noise=base.noise,
        noise_hz=base.noise_hz,
        motor_tau=base.motor_tau,
        hesitation_rate=base.hesitation_rate,
        hesitation_s=base.hesitation_s,
        start_latency=base.start_latency,
    )


def _model(name: str) -> MotionModel:
    """The motion model, loaded once per process (one serial engine: a person samples one
    future)."""
    if name not in _MODELS:
        _MODELS[name] = load_model(name, threads=1)
    return _MODELS[name]


class PaperHuman:
    """A person at one end whose intent is sampled from the paper's model (module docstring)."""

    wants_partner_force = False

    def __init__(
        self,
        traits: PaperHumanTraits,
        role: str,
        rng: np.random.Generator,
        model: str = "paper",
        name: str = "paper-human",
        sight: bool = True,
    ) -> None:
        if role not in ("robot", "human"):
            raise ValueError(f"paper-human role must be 'robot' or 'human', got {role!r}")
        if not isinstance(sight, bool):
            raise ValueError(f"paper-human sight must be true or false, got {sight!r}")
        self.traits, self.role, self.rng, self.name = traits, role, rng, name
        self.sight = sight
        self.model = _model(model)
        # a sideways push along (sin th, cos th) turns the table counter-clockwise at the circle end
        self._sign = 1.0 if role == "human" else -1.0
        self._scenario: Scenario | None = None

    def reset(self, scenario: dict) -> None:
        tr, p = self.traits, DEFAULT_PARAMS
        sc = self._scenario = (
            scenario if isinstance(scenario, Scenario) else Scenario.from_dict(scenario)
        )
        self._dt = dt = sc.dt
        self._delay = max(0, round(tr.delay / dt))
        self._every = max(1, round(tr.replan_s / dt))
        self._aim = max(1, round(tr.lookahead_s / dt))
        self._horizon = max(1, round(HORIZON_S / (dt * self.model.frame_skip)))
        self._state = self.model.incremental(sc)
        self._seen: list[np.ndarray] = []  # every observed [pose, velocity] row
        self._future: np.ndarray | None = None
        self._future_frame = 0
        self._heading = float(sc.table_init[2])
        self._side = 0.0  # its last bend: +1 / -1 along the normal (-course_y, course_x)
        self._t_start = tr.start_latency * float(self.rng.uniform(0.6, 1.4))
        self._idle_until = -1.0
        self._hand = np.zeros(2)
        self._tremor = np.zeros(2)
        self._n_ab = math.exp(-dt * 2.0 * math.pi * tr.noise_hz)
        self._n_sd = tr.noise * math.sqrt(1.0 - self._n_ab**2)
        self._h_alpha = 1.0 - math.exp(-dt / tr.motor_tau)
        self._b = p.linear_damping / p.force_scale  # action per px/s that holds the table's speed
        self._rot = (
            2.0 * p.angular_damping / (p.length * p.force_scale)
        )  # sideways action per rad/s

    def _sample(self, frame: int, scenario: Scenario) -> np.ndarray:
        """Sample a new future (as the person sees it can go: module docstring), keep it as
        ``self._future``, from ``frame`` on, and return it."""
        noise = self.model.noise(1, self._horizon, self.rng, correlation=CORRELATION)
        noise *= np.float32(self.traits.temperature)
        future = self.model.rollout_from(
            self._state.context, scenario, 1, self._horizon, noise=noise
        )[0]
        self._future = self._steer_clear(future, scenario) if self.sight else future
        self._future_frame = frame
        return self._future

    def _steer_clear(self, future: np.ndarray, scenario: Scenario) -> np.ndarray:
        """What the person makes of ``future`` once it looks at the room: the future itself when
        it goes (module docstring), else its smallest bend that goes, else the bend that stays
        clear longest."""
        steps = len(future)
        course = future[-1, :2] - future[0, :2]
        length = float(np.hypot(*course))
        if length < 1.0:  # a future at rest goes nowhere to look along
            return future
        normal = np.array((-course[1], course[0])) / length
        goal = np.asarray(scenario.goal, dtype=float)
        start = float(np.hypot(*(goal - future[0, :2])))
        contact, verdict = self._verdict(future[None], scenario, goal, start)
        if verdict[0] == GOES:
            return future
        # each bend grows until the first contact and holds after it; the last one aims the
        # future's end at the goal
        ramp = np.minimum(1.0, np.arange(1, steps + 1) / max(int(contact[0]), 1))[:, None]
        to_goal = goal - future[-1, :2]
        offsets = np.array([*BENDS, *(-b for b in BENDS)])
        variants = np.repeat(future[None], len(offsets) + 1, axis=0)
        variants[:-1, :, :2] += offsets[:, None, None] * ramp * normal
        variants[-1, :, :2] += ramp * to_goal
        offsets = np.append(offsets, math.copysign(float(np.hypot(*to_goal)), to_goal @ normal))
        contact, verdict = self._verdict(variants, scenario, goal, start)
        if self._side == 0.0:
            self._side = 1.0 if self.rng.random() < 0.5 else -1.0
        for level in (GOES, CLEAR):
            usable = np.flatnonzero(verdict == level)
            if len(usable):
                best = min(usable, key=lambda i: (abs(offsets[i]), offsets[i] * self._side < 0))
                self._side = math.copysign(1.0, offsets[best])
                return variants[best]
        return variants[int(np.argmax(contact))]

    def _verdict(
        self, futures: np.ndarray, scenario: Scenario, goal: np.ndarray, start: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per future, carried at the held heading: the step of its first contact (its length
        when none) and whether it goes (:data:`GOES`: clear until it reaches the goal or ends
        nearer to it than ``start``), is only clear (:data:`CLEAR`) or touches an obstacle or a
        wall first (:data:`BLOCKED`)."""
        n, steps = futures.shape[:2]
        poses = futures.reshape(-1, 3).copy()
        poses[:, 2] = self._heading
        codes = classify(poses, scenario, parallel=False).reshape(n, steps)
        hit = codes != NONE
        contact = np.where(hit.any(axis=1), hit.argmax(axis=1), steps)
        arrives = codes[np.arange(n), contact % steps] == SUCCESS
        clear = (contact == steps) | arrives
        nearer = np.hypot(*(goal - futures[:, -1, :2]).T) < start
        verdict = np.where(clear & (arrives | nearer), GOES, np.where(clear, CLEAR, BLOCKED))
        return contact, verdict

    def _target(self, frame: int, future: np.ndarray) -> np.ndarray:
        """The sampled future's pose ``delay + lookahead`` after the perceived one (its last
        pose beyond the horizon)."""
        ahead = frame - self._future_frame + self._delay + self._aim
        j = max(math.ceil(ahead / self.model.frame_skip) - 1, 0)
        return future[min(j, len(future) - 1)]

    def act(self, obs: dict) -> np.ndarray:
        scenario = self._scenario
        if scenario is None:
            raise RuntimeError("PaperHuman.act called before reset(scenario)")
        tr, dt = self.traits, self._dt
        frame, t = int(obs["step"]), float(obs["t"])
        self._seen.append(np.concatenate([obs["table_pose"], obs["table_velocity"]]))
        perceived = self._seen[max(0, len(self._seen) - 1 - self._delay)]
        self._state.observe(perceived[:3])
        future = self._future
        if future is None or frame - self._future_frame >= self._every:
            future = self._sample(frame, scenario)
        target = self._target(frame, future)
        x, y, th, vx, vy, _ = perceived.tolist()
        lead = (self._delay + self._aim) * dt
        want = (target[:2] - (x, y)) / lead
        speed = float(np.hypot(*want))
        if speed > MAX_SPEED:
            want *= MAX_SPEED / speed
        turn = tr.turn_gain * wrap_to_pi(self._heading - th)
        side = np.array((math.sin(th), math.cos(th)))
        push = (
            tr.effort * self._b * want
            + tr.gain / 50.0 * (want - (vx, vy))
            + self._sign * tr.effort * self._rot * turn * side
        )
        # reaction time, hesitation: the hand lets go
        if t > self._t_start and self.rng.random() < tr.hesitation_rate * dt:
            self._idle_until = t + tr.hesitation_s * float(self.rng.uniform(0.5, 1.5))
        self._tremor = self._n_ab * self._tremor + self._n_sd * self.rng.standard_normal(2)
        if t <= self._t_start or t < self._idle_until:
            self._hand *= 0.3
        else:
            self._hand += self._h_alpha * (push + self._tremor - self._hand)
        r = float(np.hypot(*self._hand))
        if r > 1.0:
            self._hand /= r
        return self._hand.copy()


def paper_human(
    role: str,
    rng: np.random.Generator,
    traits_seed: int | None = None,
    model: str = "paper",
    sight: bool = True,
) -> PaperHuman:
    """Factory for the built-in partner ``paper-human``: traits from ``traits_seed`` (the same
    person every time) or from ``rng`` (a stranger); ``model`` any checkpoint (default: the
    paper's, the point of this family); ``sight=false`` follows every sample as drawn, blind
    to the room."""
    if traits_seed is not None and (
        isinstance(traits_seed, bool) or not isinstance(traits_seed, int) or traits_seed < 0
    ):
        raise ValueError(
            f"paper-human traits_seed must be a non-negative integer, got {traits_seed!r}"
        )
    traits = draw_paper_traits(rng if traits_seed is None else np.random.default_rng(traits_seed))
    return PaperHuman(traits, role, rng, model, sight=sight)
