"""CLI commands of the learned planner: ``safeguard train`` and ``safeguard evaluate-planner``."""

from __future__ import annotations

import os
from pathlib import Path

import click

from ..contract.errors import InputError
from . import emit_json, scenario_option

#: Most random environments ``evaluate-planner`` runs at once (about 6 KB of working memory each).
MAX_EVAL_ENVS = 1_000_000
#: Most torch threads ``train`` accepts.
MAX_TRAIN_THREADS = 256


def _check_weights_out(out: str) -> None:
    """``train --out FILE``: checked before training starts (not after minutes of it)."""
    p = Path(out)
    if p.is_dir():
        raise InputError(f"--out: expected a file name, got the directory {out}")
    if p.exists() and not Path(os.path.realpath(p)).is_file():
        raise InputError(f"--out: expected a regular file name, got {out}, which exists and is not a regular file")
    parent = p.parent
    if not parent.is_dir():
        raise InputError(
            f"--out: expected an existing directory for {out}, but {parent} "
            f"{'is not a directory' if parent.exists() else 'does not exist'}"
        )


def _build(scenario_path: str | None, weights: str | None, kinds: tuple[str, ...] = ("dynamics", "task", "planner")):
    from ..contract.registry import Session
    from ..scenarios.files import load_scenario

    scenario = load_scenario(scenario_path)
    if weights is not None:
        scenario = scenario.with_params("planner", weights=weights)
    return scenario, scenario.build(Session(), kinds=kinds)


def register(main: click.Group, bench: click.Group) -> None:
    @main.command("train")
    @click.option(
        "--steps",
        type=click.IntRange(min=1),
        default=None,
        help="PPO transitions (segments) to train for [default: 3000000, about 6 min on 2 cores].",
    )
    @click.option(
        "--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Seed of PPO and of the environments."
    )
    @click.option(
        "--out", "out", type=click.Path(dir_okay=False), required=True, help="Where to write the state dict (.pt)."
    )
    @click.option(
        "--envs",
        "n_envs",
        type=click.IntRange(min=1, max=4096),
        default=None,
        help="Parallel environments [default: 32].",
    )
    @click.option(
        "--threads",
        type=click.IntRange(min=1, max=MAX_TRAIN_THREADS),
        default=1,
        show_default=True,
        help="torch CPU threads.",
    )
    @click.option("--no-progress", is_flag=True, help="No progress bar.")
    @click.option("--json", "as_json", is_flag=True, help="Print a JSON summary.")
    @scenario_option
    def train_cmd(steps, seed, out, n_envs, threads, no_progress, as_json, scenario_path):
        """Train the PPO planner without uncertainty and save its policy as a plain torch state dict."""
        from ..experiments.train import DEFAULT_ENVS, DEFAULT_STEPS, train
        from ..scenarios.files import load_scenario

        _check_weights_out(out)
        scenario = load_scenario(scenario_path)
        res = train(
            steps or DEFAULT_STEPS,
            seed,
            out,
            n_envs=n_envs or DEFAULT_ENVS,
            progress=not no_progress,
            scenario=scenario,
            threads=threads,
        )
        summary = {
            "out": res.out,
            "steps": res.steps,
            "seed": res.seed,
            "seconds": round(res.seconds, 1),
            "episodes": res.episodes,
            "recent_goal_rate": res.recent_goal_rate,
            "recent_collision_rate": res.recent_collision_rate,
            "recent_mean_return": res.recent_mean_reward,
        }
        if as_json:
            emit_json(summary)
        else:
            click.echo(
                f"wrote {res.out}: {res.steps} steps in {res.seconds:.0f} s, {res.episodes} episodes; last 1000 "
                f"episodes: goal {res.recent_goal_rate:.3f}, collision {res.recent_collision_rate:.3f}"
            )

    @main.command("evaluate-planner")
    @click.option(
        "--envs",
        "n_envs",
        type=click.IntRange(min=1, max=MAX_EVAL_ENVS),
        default=500,
        show_default=True,
        help="Random environments.",
    )
    @click.option(
        "--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Seed of the evaluation environments."
    )
    @click.option("--weights", default=None, help="Weights file (default: the scenario's [planner] weights).")
    @click.option("--json", "as_json", is_flag=True, help="Print JSON.")
    @scenario_option
    def evaluate_cmd(n_envs, seed, weights, as_json, scenario_path):
        """Run the planner alone (mode of every segment, no uncertainty) on random environments."""
        from ..experiments.env import evaluate_planner

        scenario, stack = _build(scenario_path, weights)
        res = evaluate_planner(stack.planner, n_envs, seed, task=stack.task, dynamics=stack.dynamics, scenario=scenario)
        res.pop("outcomes")
        if as_json:
            emit_json(res)
        else:
            click.echo(
                f"{res['envs']} environments (seed {seed}): goal {res['goal_rate']:.3f}, collision "
                f"{res['collision_rate']:.3f}, out of world {res['out_of_world_rate']:.3f}, timeout "
                f"{res['timeout_rate']:.3f}, mean segments {res['mean_segments']:.2f}"
            )
