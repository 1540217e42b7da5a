"""The joint co-policies (Diffusion Co-Policy and its behaviour-cloning baseline): the one home
of their data conventions, the :class:`JointPolicy` interface and :func:`load_policy`.

A co-policy maps the recent observations of the table (and, for ``diffusion-h``, the human's
recent forces) to a sequence of **joint** actions [robot fx, fy, human fx, fy] (world frame,
each in [-1, 1], the forces the episode loop applies), executed in a receding horizon.

Time. One policy step is :data:`FRAME_STEP` simulator frames (3 x 1/30 s = 0.1 s, the paper's
10 Hz). Per-frame episode arrays become per-step ones with :func:`step_states` (the state at
the start of each block of 3 frames) and :func:`step_actions` (the mean action over that
block); a trailing incomplete block is dropped. Training cuts windows from these, and
planning builds its inputs from the live history with :func:`recent_inputs`, so both agree.

Windows (the Diffusion Policy convention). At policy step ``k`` the inputs are the
observations of steps ``k - 2, k - 1, k`` (:data:`OBS_STEPS` = 3) and the prediction is the
joint actions of steps ``k - 2 ... k + 9`` (:data:`HORIZON` = 12): the sequence starts at the
first observation step, so the action for "now" is index :data:`EXECUTED` = 2. Steps before
the episode's start repeat its first step, steps after its end repeat its last (edge
padding). The human input of ``diffusion-h`` (:data:`HUMAN_DIM` = 2 values per observation
step) is, for observation step ``j``, the human's mean force over the step *before* ``j``
(the most recent force the robot has felt at that time; zeros before the episode's start):
the human's force for "now" is never an input.

Observation features (:func:`observation_features`, :data:`OBS_DIM` = 18, float32, world
frame, y down like the simulator):

====  ==========================================  =====================================
idx   value                                       scale
====  ==========================================  =====================================
0, 1  table centre x / window width, y / height   [0, 1] inside the window
2, 3  cos theta, sin theta                        [-1, 1]
4, 5  vx, vy                                      / :data:`SPEED_SCALE` (50 px/s)
6     omega                                       / :data:`SPIN_SCALE` (1 rad/s)
7, 8  goal - centre (x, y)                        / window width, / window height
9-17  3 nearest obstacles (by centre distance,    each 3 values: (centre - table) x /
      nearest first)                              width, y / height, and the obstacle's
                                                  half-diagonal / window width
====  ==========================================  =====================================

A scenario with fewer than 3 obstacles pads the missing ones with zeros: relative centre 0
and size 0 (a real obstacle's size is > 0, so size 0 marks "none").

Plans. :meth:`JointPolicy.sample` returns one plan, (:data:`HORIZON`, 4); ``warm_start`` is
the previous plan already shifted by the caller to start at the same step as this one (its
last action repeated at the end): a diffusion policy then noises that plan to an intermediate
timestep and denoises only from there (:mod:`cocarry.models.diffusion`), so consecutive plans
agree and cost fewer steps. ``steps`` overrides the number of denoising steps (ignored by
``bc``). The result is a function of the inputs and ``rng`` alone. One plan (n = 1) samples
fastest on one torch thread: the caller sets ``torch.set_num_threads(1)`` (loading a policy
leaves the thread count alone; a second thread only adds synchronisation to these small
products, and on a busy machine costs several times more).

Checkpoints: :func:`load_policy` reads ``diffusion``, ``diffusion-h`` or ``bc`` (the shipped
files in ``cocarry/checkpoints/``), a checkpoint path or a run directory (its ``best.pt``,
else ``last.pt``), weights-only. Only :mod:`cocarry.models.diffusion` imports diffusers; it is
loaded here only when a diffusion checkpoint is.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping
from contextlib import ExitStack
from importlib import resources
from pathlib import Path
from typing import Any, Protocol, Self, TypeVar, runtime_checkable

import numpy as np
import torch

from cocarry.models.checkpoint import CheckpointError, _state_problems, read_checkpoint, resolve
from cocarry.models.policy_config import PolicyConfig
from cocarry.sim.scenario import Scenario

FRAME_STEP = 3
OBS_STEPS = 3
HORIZON = 12
OBS_DIM = 18
ACTION_DIM = 4
HUMAN_DIM = 2
EXECUTED = OBS_STEPS - 1
N_OBSTACLES = 3  # nearest obstacles described per observation
SPEED_SCALE = 50.0  # px/s: about the demonstrations' typical speed
SPIN_SCALE = 1.0  # rad/s: about the demonstrations' largest spin

KINDS = ("diffusion", "diffusion-h", "bc")
_Net = TypeVar("_Net", bound=torch.nn.Module)
POLICY_FORMAT = "cocarry-copolicy"
POLICY_FORMAT_VERSION = 1
# kind -> the checkpoint shipped in cocarry/checkpoints/
BUILTIN = {
    "diffusion": "copolicy_diffusion.pt",
    "diffusion-h": "copolicy_diffusion_h.pt",
    "bc": "copolicy_bc.pt",
}


def observation_features(states: np.ndarray, scenario: Scenario) -> np.ndarray:
    """(n, 6) table states [x, y, theta, vx, vy, omega] (px, rad, px/s, rad/s) in
    ``scenario`` -> (n, :data:`OBS_DIM`) float32 features (module docstring)."""
    s = np.asarray(states, dtype=np.float64).reshape(-1, 6)
    w, h = (float(v) for v in scenario.window)
    span = np.array([w, h])
    pos = s[:, :2]
    out = np.zeros((len(s), OBS_DIM))
    out[:, 0:2] = pos / span
    out[:, 2] = np.cos(s[:, 2])
    out[:, 3] = np.sin(s[:, 2])
    out[:, 4:6] = s[:, 3:5] / SPEED_SCALE
    out[:, 6] = s[:, 5] / SPIN_SCALE
    out[:, 7:9] = (scenario.goal - pos) / span
    centres, sizes = scenario.obstacles, scenario.obstacle_sizes
    if len(centres):
        rel = centres[None, :, :] - pos[:, None, :]  # (n, K, 2)
        order = np.argsort(np.hypot(rel[..., 0], rel[..., 1]), axis=1, kind="stable")
        order = order[:, :N_OBSTACLES]
        m = order.shape[1]
        near = np.take_along_axis(rel, order[..., None], axis=1) / span  # (n, m, 2)
        half_diag = 0.5 * np.hypot(sizes[:, 0], sizes[:, 1]) / w  # (K,)
        block = np.concatenate([near, half_diag[order][..., None]], axis=2)  # (n, m, 3)
        out[:, 9 : 9 + 3 * m] = block.reshape(len(s), 3 * m)
    return out.astype(np.float32)


def step_states(states: np.ndarray) -> np.ndarray:
    """Per-frame (T, d) states -> the state at the start of each complete block of
    :data:`FRAME_STEP` frames, (T // FRAME_STEP, d): the policy steps' states."""
    n = len(states) // FRAME_STEP
    return np.asarray(states)[: n * FRAME_STEP : FRAME_STEP]


def step_actions(actions: np.ndarray) -> np.ndarray:
    """Per-frame (T, 4) actions -> the mean action over each complete block of
    :data:`FRAME_STEP` frames, (T // FRAME_STEP, 4): the policy steps' actions, aligned with
    :func:`step_states`."""
    a = np.asarray(actions, dtype=np.float64)
    n = len(a) // FRAME_STEP
    return a[: n * FRAME_STEP].reshape(n, FRAME_STEP, a.shape[1]).mean(axis=1)


def recent_inputs(
    states: np.ndarray, human_actions: np.ndarray, scenario: Scenario
) -> tuple[np.ndarray, np.ndarray]:
    """A policy's inputs at the latest frame of a live episode.

    ``states``: the per-frame states so far (t + 1, 6), the last row the state now;
    ``human_actions``: the human's applied per-frame forces so far (t, 2), one per finished
    frame. Returns ``obs`` (:data:`OBS_STEPS`, 18), the features at frames t - 6, t - 3, t
    (earlier than frame 0: frame 0, the edge padding of training), and ``human``
    (:data:`OBS_STEPS`, 2), for each of those frames the human's mean force over the
    :data:`FRAME_STEP` frames before it (zeros where that block starts before frame 0). The
    histories start at the episode's frame 0 (the padding depends on it).
    """
    s = np.asarray(states, dtype=np.float64).reshape(-1, 6)
    ha = np.asarray(human_actions, dtype=np.float64).reshape(-1, HUMAN_DIM)
    t = len(s) - 1
    if len(ha) != t:
        raise ValueError(
            f"recent_inputs needs one human force per finished frame: {t} for {len(s)} states, "
            f"got {len(ha)}"
        )
    frames = t - FRAME_STEP * np.arange(OBS_STEPS - 1, -1, -1)
    obs = observation_features(s[np.maximum(frames, 0)], scenario)
    human = np.zeros((OBS_STEPS, HUMAN_DIM), dtype=np.float32)
    for i, f in enumerate(frames):
        if f - FRAME_STEP >= 0:
            human[i] = ha[f - FRAME_STEP : f].mean(axis=0)
    return obs, human


@runtime_checkable
class JointPolicy(Protocol):
    """A co-policy: recent observations -> joint action sequences (module docstring).

    ``kind``: "diffusion", "diffusion-h" or "bc"; ``uses_human_actions``: whether ``sample``
    needs ``human_actions``; ``obs_steps``, ``horizon``, ``frame_step``: :data:`OBS_STEPS`,
    :data:`HORIZON`, :data:`FRAME_STEP` of the checkpoint; ``meta``: the checkpoint's
    metadata (training epoch, validation loss, the file it came from)."""

    kind: str
    uses_human_actions: bool
    obs_steps: int
    horizon: int
    frame_step: int
    meta: dict[str, Any]

    def sample(
        self,
        obs: np.ndarray,
        human_actions: np.ndarray | None,
        rng: np.random.Generator,
        *,
        warm_start: np.ndarray | None = None,
        steps: int | None = None,
    ) -> np.ndarray:
        """One plan (:data:`HORIZON`, 4) in [-1, 1] from ``obs`` (:data:`OBS_STEPS`, 18) and,
        when ``uses_human_actions``, ``human_actions`` (:data:`OBS_STEPS`, 2); row
        :data:`EXECUTED` is the joint action for now."""
        ...

    def sample_many(
        self,
        obs: np.ndarray,
        human_actions: np.ndarray | None,
        rng: np.random.Generator,
        n: int,
        *,
        warm_start: np.ndarray | None = None,
        steps: int | None = None,
    ) -> np.ndarray:
        """``n`` plans for the same inputs in one batch, (n, :data:`HORIZON`, 4)."""
        ...


class CheckpointPolicy:
    """What the shipped co-policies (:class:`~cocarry.models.diffusion.DiffusionPolicy`,
    :class:`~cocarry.models.bc.BCPolicy`) share: their network (in eval mode), training
    configuration, normalisation statistics (float32 arrays) and checkpoint meta, built from a
    checked checkpoint part by :meth:`from_checkpoint` through the subclass's ``make_net``;
    :meth:`sample` is one plan of the subclass's :meth:`sample_many`."""

    obs_steps = OBS_STEPS
    horizon = HORIZON
    frame_step = FRAME_STEP

    def __init__(
        self,
        net: torch.nn.Module,
        config: PolicyConfig,
        normalization: Mapping[str, np.ndarray],
        meta: Mapping[str, Any] | None = None,
    ) -> None:
        self.net = net.eval()
        self.config = config
        self.norm = {k: np.asarray(v, dtype=np.float32) for k, v in normalization.items()}
        self.meta: dict[str, Any] = dict(meta or {})

    @staticmethod
    def make_net(config: PolicyConfig) -> torch.nn.Module:
        """The untrained network of ``config`` (each subclass names its own)."""
        raise NotImplementedError

    @classmethod
    def from_checkpoint(cls, part: Mapping[str, Any], where: str) -> Self:
        """The policy of a checked co-policy model dict (:func:`policy_part`)."""
        config = checkpoint_config(part, where)
        net = load_weights(cls.make_net(config), part, where)
        return cls(
            net, config, normalization_arrays(part["normalization"], where), part.get("meta")
        )

    def sample(
        self,
        obs: np.ndarray,
        human_actions: np.ndarray | None,
        rng: np.random.Generator,
        *,
        warm_start: np.ndarray | None = None,
        steps: int | None = None,
    ) -> np.ndarray:
        """One plan: :meth:`sample_many` with ``n = 1`` (:meth:`JointPolicy.sample`)."""
        return self.sample_many(obs, human_actions, rng, 1, warm_start=warm_start, steps=steps)[0]

    def sample_many(
        self,
        obs: np.ndarray,
        human_actions: np.ndarray | None,
        rng: np.random.Generator,
        n: int,
        *,
        warm_start: np.ndarray | None = None,
        steps: int | None = None,
    ) -> np.ndarray:
        """``n`` plans in one batch (:meth:`JointPolicy.sample_many`; each subclass's)."""
        raise NotImplementedError


def check_inputs(
    policy: JointPolicy, obs: np.ndarray, human_actions: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray | None]:
    """``obs`` and ``human_actions`` as float32 arrays of the shapes ``policy`` needs (a
    ValueError naming the wrong one otherwise); ``human_actions`` is None for policies that do
    not use it."""
    o = np.asarray(obs, dtype=np.float32)
    if o.shape != (OBS_STEPS, OBS_DIM):
        raise ValueError(f"obs must have shape ({OBS_STEPS}, {OBS_DIM}), got {o.shape}")
    if not policy.uses_human_actions:
        return o, None
    if human_actions is None:
        raise ValueError(f"the {policy.kind!r} policy needs human_actions ({OBS_STEPS}, 2)")
    h = np.asarray(human_actions, dtype=np.float32)
    if h.shape != (OBS_STEPS, HUMAN_DIM):
        raise ValueError(f"human_actions must have shape ({OBS_STEPS}, {HUMAN_DIM}), got {h.shape}")
    return o, h


def policy_part(obj: Mapping[str, Any], where: str) -> Mapping[str, Any]:
    """The model dict of a co-policy checkpoint (a training checkpoint's ``"model"``), after
    checking its format; CheckpointError naming ``where`` otherwise."""
    if isinstance(obj.get("model"), Mapping):
        obj = obj["model"]
    if obj.get("format") != POLICY_FORMAT:
        raise CheckpointError(
            f"{where}: not a {POLICY_FORMAT} checkpoint (format {obj.get('format')!r})"
        )
    if obj.get("format_version") != POLICY_FORMAT_VERSION:
        raise CheckpointError(
            f"{where}: co-policy checkpoint format version {obj.get('format_version')!r}; "
            f"this cocarry reads {POLICY_FORMAT_VERSION}"
        )
    if obj.get("kind") not in KINDS:
        raise CheckpointError(
            f"{where}: unknown co-policy kind {obj.get('kind')!r}; known: {list(KINDS)}"
        )
    for key in ("config", "state_dict", "normalization"):
        if not isinstance(obj.get(key), Mapping):
            raise CheckpointError(f"{where}: checkpoint has no {key!r} dict")
    return obj


def checkpoint_config(part: Mapping[str, Any], where: str) -> PolicyConfig:
    """The :class:`~cocarry.models.policy_config.PolicyConfig` of a checked model dict."""
    try:
        config = PolicyConfig.from_dict(part["config"], where=f"{where}: config")
    except ValueError as exc:
        raise CheckpointError(f"{where}: incompatible config: {exc}") from None
    if config.model != part["kind"]:
        raise CheckpointError(f"{where}: kind {part['kind']!r} but config model {config.model!r}")
    return config


def load_weights(net: _Net, part: Mapping[str, Any], where: str) -> _Net:
    """``net`` (eval mode) with the model dict's weights, after checking that every parameter
    is there with the shape the config gives it (CheckpointError naming each otherwise)."""
    problems = _state_problems(net, part["state_dict"], part["config"])
    if problems:
        raise CheckpointError(f"{where}: incompatible checkpoint: " + "; ".join(problems))
    net.load_state_dict(part["state_dict"])
    return net.eval()


NORMALIZATION = {
    "obs_mean": OBS_DIM,
    "obs_std": OBS_DIM,
    "act_min": ACTION_DIM,
    "act_max": ACTION_DIM,
}


def normalization_arrays(norm: Mapping[str, Any], where: str) -> dict[str, np.ndarray]:
    """The stored normalisation (:data:`NORMALIZATION`: observation mean and std, action
    minimum and maximum) as float32 arrays, checked for the keys and sizes it needs."""
    out = {}
    for key, size in NORMALIZATION.items():
        value = np.asarray(norm.get(key, []), dtype=np.float32).reshape(-1)
        if value.shape != (size,) or not np.all(np.isfinite(value)):
            raise CheckpointError(f"{where}: normalization {key!r} must be {size} finite numbers")
        out[key] = value
    return out


def normalize_actions(a: Any, norm: Mapping[str, np.ndarray]) -> Any:
    """Joint actions (array or tensor, last axis 4) -> [-1, 1] by their training range
    ``act_min`` .. ``act_max``."""
    lo, hi = norm["act_min"], norm["act_max"]
    return (a - lo) / (hi - lo) * 2.0 - 1.0


def denormalize_actions(a: np.ndarray, norm: Mapping[str, np.ndarray]) -> np.ndarray:
    """The inverse of :func:`normalize_actions`."""
    lo, hi = norm["act_min"], norm["act_max"]
    return (a + 1.0) / 2.0 * (hi - lo) + lo


def policy_payload(
    net: torch.nn.Module,
    config: PolicyConfig,
    normalization: Mapping[str, np.ndarray],
    meta: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """A co-policy model checkpoint dict: format, ``kind`` (``config.model``), the config,
    the weights, the normalisation and ``meta`` (json-like)."""
    return {
        "format": POLICY_FORMAT,
        "format_version": POLICY_FORMAT_VERSION,
        "kind": config.model,
        "config": config.to_dict(),
        "state_dict": {k: v.detach().clone() for k, v in net.state_dict().items()},
        "normalization": {k: torch.as_tensor(np.asarray(v)) for k, v in normalization.items()},
        "meta": dict(meta or {}),
    }


def build_policy(obj: Mapping[str, Any], where: str = "checkpoint") -> JointPolicy:
    """The policy of a checkpoint dict (model or training checkpoint)."""
    part = policy_part(obj, where)
    if part["kind"] == "bc":
        from cocarry.models.bc import BCPolicy

        return BCPolicy.from_checkpoint(part, where)
    from cocarry.models.diffusion import DiffusionPolicy

    return DiffusionPolicy.from_checkpoint(part, where)


def builtin_checkpoint(kind: str) -> resources.abc.Traversable:
    """The checkpoint of ``kind`` shipped inside the package (:data:`BUILTIN`)."""
    return resources.files("cocarry") / "checkpoints" / BUILTIN[kind]


@functools.lru_cache(maxsize=16)
def _load(spec: str) -> JointPolicy:
    with ExitStack() as stack:
        if spec in BUILTIN:
            file = stack.enter_context(resources.as_file(builtin_checkpoint(spec)))
            if not Path(file).is_file():
                raise CheckpointError(
                    f"{file}: the {spec!r} co-policy checkpoint is missing from this installation"
                )
        else:
            file = resolve(spec)
        policy = build_policy(read_checkpoint(file), str(file))
    policy.meta.setdefault("checkpoint", str(file))
    return policy


def load_policy(spec: str | os.PathLike[str]) -> JointPolicy:
    """The co-policy named by ``spec``: ``"diffusion"``, ``"diffusion-h"``, ``"bc"`` (the
    shipped checkpoints; a file or directory of that name needs a path such as
    ``./bc``), a checkpoint file, or a run directory (its ``best.pt``, the EMA weights at the
    best validation loss, else ``last.pt``). Cached per process by ``spec`` (the policy is
    read-only; sampling keeps no state). Raises CheckpointError naming the file and what is
    wrong."""
    key = str(spec) if str(spec) in BUILTIN else str(Path(spec).resolve())
    return _load(key)
