"""The partner plug-in protocol: anything that holds one end of the table.

A simulated person, a replayed demonstration, a planner or a real person at the keyboard all
look the same to the episode runner::

    factory(role: str, rng: numpy.random.Generator) -> partner     # role: "human" or "robot"
    partner.reset(scenario: dict) -> None
    partner.act(obs: dict) -> numpy array of shape (2,)            # world-frame force in [-1, 1]

``scenario`` is :meth:`cocarry.sim.scenario.Scenario.to_dict` (``table_init``, ``goal``,
``obstacles``, ``obstacle_sizes``, ``window``, ``dt``, ``name``, ``map_set``). ``obs`` holds
``t`` (s), ``step``, ``table_pose`` [x, y, theta], ``table_velocity`` [vx, vy, omega] and
``own_last_action`` [fx, fy]; a partner never sees the other's force, only how the table
moves. A partner that sets ``wants_partner_force = True`` also gets ``partner_force``, the
other agent's last applied action as a force sensor at its handle would read it (planners).

A partner may also have ``close()``, called by whoever made it once it is done (planners that
plan on a background thread stop it there); :func:`close_partners` calls it where present. A
partner whose ``realtime`` attribute is true plans in wall-clock time apart from ``act``; the
episode runner then paces its episodes at 30 Hz (:mod:`cocarry.data.pacing`). One with
``planning_stats()`` has that dict stored with each real-time episode.

``role`` says which handle it holds: "robot" = player 1 (triangle end), "human" = player 2
(circle end). Partners are named on the command line either by a registered name or by import
path ``package.module:factory``, either optionally followed by factory options:
``vrnn?n_candidates=32&plan_every=3``.

Registered names are the entry points of the group ``cocarry.partners`` (:data:`ENTRY_POINT_GROUP`)
of every installed distribution, read once per process (:func:`registered_partners`). cocarry
registers its own (``idle``, ``follower``, ``sim-human``, ``rrt``, ``rrt-offline``,
``rrt-central``, ``vrnn``, ``vrnn-offline``, ``paper-human``, ``diffusion``, ``diffusion-h``,
``bc`` and their ``-offline`` forms) in its ``pyproject.toml``, and a
third-party package registers its partners the same way::

    [project.entry-points."cocarry.partners"]
    my-partner = "mypkg.partners:make_partner"

This module names no module above it: the registry is installed metadata, so the partner layer
stays below the planners whose factories it resolves. A name that two installed distributions
register with different targets is an error naming both (never a silent pick).
"""

from __future__ import annotations

import functools
import importlib
import math
from collections.abc import Callable, Mapping
from importlib.metadata import entry_points
from typing import Any, Protocol, runtime_checkable

import numpy as np

ROLES = ("robot", "human")


@runtime_checkable
class Partner(Protocol):
    def reset(self, scenario: dict) -> None: ...

    def act(self, obs: dict) -> np.ndarray: ...


PartnerFactory = Callable[[str, np.random.Generator], Partner]

ENTRY_POINT_GROUP = "cocarry.partners"


class PartnerError(ValueError):
    """A partner spec that cannot be resolved, or a partner that broke the protocol."""


@functools.cache
def _registry() -> tuple[dict[str, str], dict[str, tuple[str, ...]]]:
    """(name -> "module:factory", name -> the differing targets of a name registered twice)."""
    targets: dict[str, set[str]] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        # the value without a trailing "[extras]" (the packaging spec allows one)
        targets.setdefault(ep.name, set()).add(ep.value.partition("[")[0].strip())
    unique = {name: next(iter(vals)) for name, vals in targets.items() if len(vals) == 1}
    clashes = {name: tuple(sorted(vals)) for name, vals in targets.items() if len(vals) > 1}
    return unique, clashes


def registered_partners() -> Mapping[str, str]:
    """Registered partner names -> their ``module:factory`` targets: the entry points of group
    :data:`ENTRY_POINT_GROUP` of the installed distributions, read once per process (installing
    a package while cocarry runs takes a restart). Names registered twice with different
    targets are left out (resolving one is a :class:`PartnerError`)."""
    return dict(_registry()[0])


def resolve_factory(spec: str) -> PartnerFactory:
    """The factory for a registered name or a ``module:attribute`` import path."""
    registry, clashes = _registry()
    if spec in clashes:
        raise PartnerError(
            f"partner {spec!r} is registered by more than one installed package, "
            f"as {' and '.join(clashes[spec])}: name one by its import path"
        )
    target = registry.get(spec, spec)
    if ":" not in target:
        names = ", ".join(sorted(registry))
        raise PartnerError(
            f"unknown partner {spec!r}: use one of [{names}] "
            "or an import path 'package.module:factory'"
        )
    module_name, _, attr = target.partition(":")
    if not module_name or not attr:
        raise PartnerError(f"partner {spec!r}: an import path reads 'package.module:factory'")
    try:
        module = importlib.import_module(module_name)
    except (ImportError, ValueError) as exc:  # ValueError: a relative or malformed module name
        raise PartnerError(
            f"partner {spec!r}: cannot import module {module_name!r} ({exc})"
        ) from exc
    factory: Any = module
    for part in attr.split("."):  # "module:Class.method", as entry points allow
        factory = getattr(factory, part, None)
    if not callable(factory):
        raise PartnerError(f"partner {spec!r}: {module_name!r} has no callable {attr!r}")
    return factory


def check_factory(
    factory: Callable[..., Any], spec: str, options: dict[str, Any] | None = None
) -> None:
    """Raise :class:`PartnerError` unless ``factory`` can be called as
    ``factory(role, rng, **options)``: its signature (read with :func:`inspect.signature`,
    without calling it) names at least two positional parameters and accepts ``options``.
    This keeps callables that are no partner factory (``os:system``) from ever being called."""
    import inspect

    try:
        sig = inspect.signature(factory)
    except (TypeError, ValueError):
        raise PartnerError(
            f"partner {spec!r} is not a partner factory: its signature cannot be read; "
            "expected factory(role, rng, **options)"
        ) from None
    positional = [
        p for p in sig.parameters.values() if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)
    ]
    if len(positional) < 2:
        raise PartnerError(
            f"partner {spec!r} is not a partner factory: its signature is {sig}, "
            "expected factory(role, rng, **options)"
        )
    try:
        sig.bind("robot", None, **(options or {}))
    except TypeError as exc:
        what = f"options {sorted(options)}" if options else "(role, rng)"
        raise PartnerError(
            f"partner {spec!r} does not take {what}: its factory is {sig} ({exc})"
        ) from None


def check_partner_spec(spec: str) -> None:
    """Resolve ``spec`` (name or import path, with options) and check its factory's signature
    (:func:`check_factory`) without building a partner: the up-front check of a command line."""
    name, options = split_spec(spec)
    check_factory(resolve_factory(name), spec, options)


def split_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """``"name?key=value&key=value"`` -> (name, options); values are read as YAML scalars
    (:func:`cocarry.io.userfiles.parse_yaml`), so ``n_candidates=32`` is an int, ``realtime=false``
    a bool and ``budget=1e9`` a float. A value YAML cannot read, or one with a tag
    (``!!python/...``), is a :class:`PartnerError` naming the option."""
    from cocarry.io.userfiles import parse_yaml

    if not isinstance(spec, str) or not spec.partition("?")[0]:
        raise PartnerError(f"partner spec must be a name or module:factory, got {spec!r}")
    name, _, query = spec.partition("?")
    options: dict[str, Any] = {}
    for item in filter(None, query.split("&")):
        key, eq, value = item.partition("=")
        if not eq or not key.isidentifier():
            raise PartnerError(f"partner {spec!r}: option {item!r} must look like key=value")
        if key in options:
            raise PartnerError(f"partner {spec!r}: option {key!r} is given twice")
        options[key] = parse_yaml(value, f"partner {spec!r}: option {key!r}", PartnerError)
    return name, options


def make_partner(spec: str, role: str, rng: np.random.Generator) -> Partner:
    """Build a partner for ``role`` from a name or import path, optionally followed by
    ``?key=value&...`` options passed to the factory as keyword arguments."""
    if role not in ROLES:
        raise PartnerError(f"role must be one of {ROLES}, got {role!r}")
    name, options = split_spec(spec)
    factory = resolve_factory(name)
    check_factory(factory, spec, options)
    try:
        partner = factory(role, rng, **options)
    except TypeError as exc:  # a **settings factory passes options on to what rejects them
        if not options:
            raise
        raise PartnerError(
            f"partner {name!r} does not take options {sorted(options)}: {exc}"
        ) from exc
    if not isinstance(partner, Partner):
        raise PartnerError(f"partner {spec!r} for role {role!r} lacks reset(scenario) / act(obs)")
    return partner


def close_partners(*partners: Any) -> None:
    """Call ``close()`` on each partner that has one (the others need no clean-up)."""
    for partner in partners:
        close = getattr(partner, "close", None)
        if callable(close):
            close()


def checked_action(partner: Any, action: Any, role: str) -> np.ndarray:
    """A partner's output as a float64 (2,) force in [-1, 1]; a wrong shape or NaN is an error
    naming the partner (never a NaN state later)."""
    # plain floats: numpy's isfinite/clip cost microseconds on a 2-vector, every step
    if type(action) is np.ndarray and action.ndim == 1 and action.dtype == np.float64:
        a = action
    else:
        try:
            a = np.asarray(action, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            a = np.zeros(0)
    if a.shape == (2,):
        x, y = a.tolist()
        if math.isfinite(x) and math.isfinite(y):
            return np.array((min(1.0, max(-1.0, x)), min(1.0, max(-1.0, y))))
    raise PartnerError(
        f"{role} partner {type(partner).__name__} returned {action!r}; expected 2 finite numbers"
    )


def observation(
    t: float,
    step: int,
    state: np.ndarray,
    own_last_action: np.ndarray,
    partner_force: np.ndarray | None = None,
) -> dict[str, Any]:
    """The ``obs`` dict a partner receives, from the table state row [x, y, th, vx, vy, om]."""
    # one private copy of the row (pose and velocity are views of it); .copy() of a float64
    # array is the cheap path, taken every step by the episode runner
    if type(state) is np.ndarray and state.dtype == np.float64 and state.shape == (6,):
        s = state.copy()
    else:
        s = np.array(state[:6], dtype=np.float64)
    if type(own_last_action) is np.ndarray and own_last_action.dtype == np.float64:
        own = own_last_action.copy()
    else:
        own = np.array(own_last_action, dtype=np.float64)
    obs = {
        "t": float(t),
        "step": int(step),
        "table_pose": s[:3],
        "table_velocity": s[3:6],
        "own_last_action": own,
    }
    if partner_force is not None:
        obs["partner_force"] = np.asarray(partner_force, dtype=np.float64).copy()
    return obs
