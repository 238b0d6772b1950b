"""The ``ppo`` planner: the paper's learned planner (MLP [64, 64, 64, 32], LeakyReLU, Gaussian over (kω, kv)).

Weights are a plain torch state dict (``safeguard train`` writes one; ``weights/ppo_rover.pt`` ships with
the package), loaded with ``torch.load(..., weights_only=True)`` — nothing is unpickled — and checked key
by key and shape by shape. Inference runs in numpy float64 on the loaded tensors (torch only loads; no
stable-baselines3 at run time) and is batched: ``propose_batch`` takes many observations at once.

Scenario parameters (``[planner]``): ``weights`` ("builtin", a path, or ``"package:NAME/PATH"``: a file shipped
inside an installed package, e.g. a plugin distribution's own trained weights), ``sampling`` ("fixed": std ``std``
around the mean, the paper's code; "policy": the policy's own learned std), ``std`` (0.5).
"""

from __future__ import annotations

import math
import zipfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from safeguard_core import hookimpl
from safeguard_core.contract.errors import InputError, WeightsError
from safeguard_core.contract.kinds import Planner, Reference, TrajectoryDistribution
from safeguard_core.contract.resources import is_package_file, package_file

from .task import OBS_DIM as ROVER_OBS_DIM

HIDDEN = (64, 64, 64, 32)
N_ACTIONS = 2  # the rover's (k_omega, k_v); with dynamics injected, the dynamics' n_params
LEAKY_SLOPE = 0.01  # torch.nn.LeakyReLU default, as trained
SAMPLING_MODES = ("fixed", "policy")
MAX_REDRAWS = 100  # rejection rounds before the remaining draws use the inverse CDF (same distribution)


def expected_shapes(
    n_obs: int = ROVER_OBS_DIM, hidden: Sequence[int] = HIDDEN, n_act: int = N_ACTIONS
) -> dict[str, tuple[int, ...]]:
    """Key -> shape of the state dict the planner loads (what ``safeguard train`` writes)."""
    shapes: dict[str, tuple[int, ...]] = {}
    width = n_obs
    for i, h in enumerate(hidden):
        shapes[f"pi.{2 * i}.weight"] = (h, width)
        shapes[f"pi.{2 * i}.bias"] = (h,)
        width = h
    shapes["mean.weight"] = (n_act, width)
    shapes["mean.bias"] = (n_act,)
    shapes["log_std"] = (n_act,)
    return shapes


def builtin_weights_path() -> Path:
    return Path(str(resources.files("safeguard_reference").joinpath("weights/ppo_rover.pt")))


def load_weights(weights: Any = "builtin", n_obs: int = ROVER_OBS_DIM, n_act: int = N_ACTIONS) -> dict[str, np.ndarray]:
    """Load and validate a state dict (path, ``"builtin"`` or an in-memory mapping of tensors/arrays) for
    observations of ``n_obs`` floats (the task's ``observation_dim``) and ``n_act`` trajectory parameters.

    Raises ``WeightsError`` (one line: what was expected, what arrived) for a missing, unreadable or
    truncated file, a file that is not a plain state dict, missing/unexpected keys, wrong shapes or
    non-finite values.
    """
    if isinstance(weights, Mapping):
        raw: Any = weights
        where = "planner weights (in-memory state dict)"
    else:
        if isinstance(weights, str) and weights == "builtin":
            path = builtin_weights_path()
        elif is_package_file(weights):
            try:
                path = package_file(weights)
            except InputError as exc:
                raise WeightsError(f"planner weights: {exc}") from None
        elif isinstance(weights, (str, Path)):
            path = Path(weights).expanduser()
        else:
            raise WeightsError(
                f'planner weights: expected "builtin", a file path or a state dict, got {type(weights).__name__}'
            )
        where = f"planner weights {path}"
        if path.is_dir():
            raise WeightsError(f"{where}: expected a torch state dict file, got a directory")
        if not path.is_file():
            found = "it is not a regular file" if path.exists() else "no such file exists"
            raise WeightsError(f"{where}: expected a torch state dict file, but {found}")
        raw = _torch_load(path, where)
    if not isinstance(raw, Mapping):
        raise WeightsError(f"{where}: expected a state dict (mapping of name -> tensor), got {type(raw).__name__}")
    want = expected_shapes(n_obs, n_act=n_act)
    missing = [k for k in want if k not in raw]
    unexpected = [k for k in raw if k not in want]
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing {', '.join(missing[:4])}{' …' if len(missing) > 4 else ''}")
        if unexpected:
            parts.append(f"unexpected {', '.join(map(str, unexpected[:4]))}{' …' if len(unexpected) > 4 else ''}")
        raise WeightsError(f"{where}: expected the keys {', '.join(want)}; got {'; '.join(parts)}")
    out: dict[str, np.ndarray] = {}
    for key, shape in want.items():
        value = raw[key]
        try:
            arr = value.detach().cpu().double().numpy() if hasattr(value, "detach") else np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise WeightsError(
                f"{where}: {key}: expected a tensor of shape {shape}, got {type(value).__name__}"
            ) from None
        if arr.shape != shape:
            raise WeightsError(f"{where}: {key}: expected shape {shape}, got {tuple(arr.shape)}")
        if not np.all(np.isfinite(arr)):
            raise WeightsError(f"{where}: {key}: expected finite numbers, got NaN or infinity")
        out[key] = arr
    return out


def _torch_load(path: Path, where: str) -> Any:
    """``torch.load(path, weights_only=True)`` with every failure turned into one ``WeightsError`` line."""
    import pickle
    import re
    import warnings

    import torch

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        text = str(exc)
        m = re.search(r"WeightsUnpickler error:\s*([^\n]+)", text)
        detail = (m.group(1) if m else (text.strip().splitlines() or [type(exc).__name__])[0]).strip()[:160]
        g = re.search(r"GLOBAL (\S+)", detail)
        if g or "Unsupported global" in detail or "Unsupported class" in detail:
            what = g.group(1) if g else detail
            raise WeightsError(
                f"{where}: expected a plain state dict of tensors, got a pickle of other objects "
                f"(refused to unpickle {what})"
            ) from None
        raise WeightsError(
            f"{where}: expected a torch state dict file, got a file torch cannot read ({detail})"
        ) from None
    except (
        RuntimeError,
        EOFError,
        zipfile.BadZipFile,
        OSError,
        ValueError,
        AttributeError,
        KeyError,
        TypeError,
        IndexError,
        UnicodeDecodeError,
    ) as exc:
        detail = (str(exc).strip().splitlines() or [""])[0][:160]
        kind = "an empty file" if path.stat().st_size == 0 else "a truncated or corrupt file"
        raise WeightsError(
            f"{where}: expected a torch state dict file, got {kind} "
            f"({type(exc).__name__}{': ' + detail if detail else ''})"
        ) from None


def _ndtr(x: np.ndarray) -> np.ndarray:
    from scipy.special import ndtr

    return ndtr(x)


def redraw_into_limits(
    rng: np.random.Generator, mean: np.ndarray, std: np.ndarray, low: np.ndarray, high: np.ndarray, n: int
) -> np.ndarray:
    """``n`` draws of ``N(mean, diag std²)`` restricted to ``[low, high]``: out-of-limit entries are redrawn
    (vectorised, the paper's code). ``mean (..., d)`` -> samples ``(..., n, d)``.

    Entries still outside after ``MAX_REDRAWS`` rounds (a mean far outside the limits) are drawn by the
    inverse CDF of the same truncated normal, so the loop always ends and the distribution is unchanged.
    """
    from scipy.special import ndtri

    mean = np.asarray(mean, float)[..., None, :]
    std = np.broadcast_to(np.asarray(std, float)[..., None, :], mean.shape)
    shape = mean.shape[:-2] + (int(n), mean.shape[-1])
    mean_b = np.broadcast_to(mean, shape)
    std_b = np.broadcast_to(std, shape)
    x = mean_b + std_b * rng.standard_normal(shape)
    bad = (x < low) | (x > high)
    for _ in range(MAX_REDRAWS):
        if not bad.any():
            break
        x[bad] = mean_b[bad] + std_b[bad] * rng.standard_normal(int(bad.sum()))
        bad = (x < low) | (x > high)
    if bad.any():
        lo_b = np.broadcast_to(low, shape)[bad]
        hi_b = np.broadcast_to(high, shape)[bad]
        m, s = mean_b[bad], std_b[bad]
        a, b = _ndtr((lo_b - m) / s), _ndtr((hi_b - m) / s)
        u = a + (b - a) * rng.uniform(size=int(bad.sum()))
        x[bad] = m + s * ndtri(np.clip(u, 1e-300, 1 - 1e-16))
    return np.clip(x, low, high)


@dataclass
class PPODistribution(TrajectoryDistribution):
    """Gaussian over ``(kω, kv)`` restricted to ``[low, high]``; ``mean``/``std`` are ``(..., 2)`` (a batch
    from ``propose_batch`` has leading dimensions). ``policy_std`` is the network's own std."""

    mean: np.ndarray = None  # type: ignore[assignment]
    std: np.ndarray = None  # type: ignore[assignment]
    policy_std: np.ndarray = None  # type: ignore[assignment]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.mean.shape[:-1]

    def mode(self) -> np.ndarray:
        """The mean clipped into the limits: ``(..., 2)``."""
        return np.clip(self.mean, self.low, self.high)

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``(n, 2)`` (batched: ``(..., n, 2)``) samples inside ``[low, high]``."""
        if not isinstance(rng, np.random.Generator):
            raise InputError(f"sample: expected a numpy.random.Generator, got {type(rng).__name__}")
        if isinstance(n, bool) or int(n) != n or n < 0:
            raise InputError(f"sample: expected an integer n >= 0, got {n!r}")
        return redraw_into_limits(rng, self.mean, self.std, self.low, self.high, int(n))

    def __getitem__(self, index: Any) -> "PPODistribution":
        return PPODistribution(
            self.low,
            self.high,
            self.mean[index],
            np.broadcast_to(self.std, self.mean.shape)[index],
            np.broadcast_to(self.policy_std, self.mean.shape)[index],
        )


class PPOPlanner(Planner):
    """The learned planner. Observations are the injected task's (``task.observation_dim`` floats; 12 of the
    ``rover-boxes`` task when built without a task); ``propose``/``propose_batch`` -> ``PPODistribution``;
    ``references(x0, params)`` -> segment + fail-safe tail via ``make_references``."""

    def __init__(
        self,
        weights: Any = "builtin",
        sampling: str = "fixed",
        std: float = 0.5,
        *,
        dynamics: Any = None,
        task: Any = None,
    ) -> None:
        if sampling not in SAMPLING_MODES:
            raise InputError(f"sampling: expected one of {', '.join(SAMPLING_MODES)}, got {sampling!r}")
        if isinstance(std, bool) or not isinstance(std, (int, float)) or not math.isfinite(std) or std <= 0:
            raise InputError(f"std: expected a positive finite number, got {std!r}")
        self.sampling = sampling
        self.std = float(std)
        self.dynamics = dynamics
        self.task = task
        self.n_obs = int(task.observation_dim) if task is not None else ROVER_OBS_DIM
        if dynamics is not None:
            self.low = np.asarray(dynamics.param_low, float).copy()
            self.high = np.asarray(dynamics.param_high, float).copy()
        else:  # the reference scenario's limits
            self.low, self.high = np.full(N_ACTIONS, -0.5), np.full(N_ACTIONS, 0.5)
        self.n_act = int(self.low.shape[0])
        self.weights_source = (
            "builtin"
            if isinstance(weights, str) and weights == "builtin"
            else ("<state dict>" if isinstance(weights, Mapping) else str(weights))
        )
        self.params = load_weights(weights, self.n_obs, self.n_act)
        self._layers = [
            (self.params[f"pi.{2 * i}.weight"], self.params[f"pi.{2 * i}.bias"]) for i in range(len(HIDDEN))
        ]
        self.policy_std = np.exp(self.params["log_std"])

    def __repr__(self) -> str:
        return f"PPOPlanner(weights={self.weights_source!r}, sampling={self.sampling!r}, std={self.std})"

    def content_fingerprint(self) -> str:
        """The loaded weights by content hash (a plan certificate's fingerprint binds them, not their file name)."""
        from safeguard_core.analysis.certificate import array_digest

        return array_digest(self.params)

    # -- inference ----------------------------------------------------------------------------------
    def mean(self, observations: np.ndarray) -> np.ndarray:
        """Raw (unclipped) policy mean ``(..., n_act)`` for observations ``(..., n_obs)``."""
        h = np.asarray(observations, float)
        for W, b in self._layers:
            h = h @ W.T + b
            h = np.where(h > 0, h, LEAKY_SLOPE * h)
        return h @ self.params["mean.weight"].T + self.params["mean.bias"]

    def _check_obs(self, observation: Any, batched: bool) -> np.ndarray:
        obs = (
            np.asarray(observation, dtype=float)
            if not isinstance(observation, np.ndarray)
            else observation.astype(float, copy=False)
        )
        ok = obs.shape[-1:] == (self.n_obs,) and (obs.ndim >= 1 if batched else obs.ndim == 1)
        if not ok:
            want = f"(..., {self.n_obs})" if batched else f"({self.n_obs},)"
            raise InputError(f"ppo planner: expected an observation of shape {want}, got shape {obs.shape}")
        if not np.all(np.isfinite(obs)):
            raise InputError("ppo planner: expected a finite observation, got NaN or infinity")
        return obs

    def _distribution(self, mean: np.ndarray) -> PPODistribution:
        std = self.policy_std if self.sampling == "policy" else np.full(self.n_act, self.std)
        return PPODistribution(
            self.low,
            self.high,
            mean,
            np.broadcast_to(std, mean.shape).copy(),
            np.broadcast_to(self.policy_std, mean.shape).copy(),
        )

    def propose(self, observation: np.ndarray) -> PPODistribution:
        """``observation (n_obs,)`` -> the distribution for the next segment."""
        return self._distribution(self.mean(self._check_obs(observation, batched=False)))

    def propose_batch(self, observations: np.ndarray) -> PPODistribution:
        """Observations ``(..., n_obs)`` -> one batched distribution (``mode() (..., 2)``,
        ``sample -> (..., n, 2)``)."""
        return self._distribution(self.mean(self._check_obs(observations, batched=True)))

    # -- parameters -> references ---------------------------------------------------------------------
    def references(self, x0: np.ndarray, params: np.ndarray) -> Reference:
        """Trajectory parameters ``(..., 2)`` from ``x0 (n_x,)`` -> references (segment + fail-safe tail),
        batch shape ``params.shape[:-1]``; ``segment_end`` marks where the tail begins."""
        if self.dynamics is None:
            raise InputError("ppo planner: references() needs the dynamics; build the planner with dynamics=...")
        from safeguard_core.contract.references import make_references

        p = np.asarray(params, dtype=float)
        if p.shape[-1:] != (self.n_act,):
            raise InputError(f"ppo planner: expected parameters of shape (..., {self.n_act}), got {p.shape}")
        if np.any(p < self.low - 1e-12) or np.any(p > self.high + 1e-12):
            raise InputError(
                f"ppo planner: expected parameters within [{self.low.tolist()}, {self.high.tolist()}], "
                "got values outside"
            )
        return make_references(self.dynamics, x0, p)

    def distribution_references(
        self, x0: np.ndarray, dist: PPODistribution, rng: np.random.Generator | None = None, n: int = 0
    ) -> tuple[np.ndarray, Reference]:
        """The mode followed by ``n`` samples as one batch: returns ``(params (1+n, 2), references)``."""
        params = dist.mode()[None, :]
        if n:
            if rng is None:
                raise InputError("distribution_references: expected a numpy.random.Generator to draw samples")
            params = np.concatenate([params, dist.sample(rng, n)], axis=0)
        return params, self.references(x0, params)


@hookimpl
def safeguard_register_planners(register):
    register("ppo", PPOPlanner)
