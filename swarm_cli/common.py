"""Helpers shared by the `swarm` commands: JSON output, progress, models and evaluators."""

from __future__ import annotations

import math
from typing import Any

import click

from shared import strict_json
from swarm.params import SEED_MAX, Cost, Model, model_by_name

MODEL_HELP = "Model preset: M1 (Experiment I) or M2 (Experiment II, disturbed followers)."


class FiniteRange(click.FloatRange):
    """click.FloatRange that also refuses NaN and ±inf (NaN passes every comparison FloatRange makes)."""

    name = "finite float range"

    def convert(self, value, param, ctx):
        rv = click.FLOAT.convert(value, param, ctx)
        if not math.isfinite(rv):
            self.fail(f"{value!r} is not a finite number.", param, ctx)
        return super().convert(rv, param, ctx)


JSON_HELP = "Print a JSON summary, alone on standard output (the report goes to standard error)."


def emit_json(obj: dict[str, Any]) -> None:
    """The JSON summary of ``--json``: the only thing such a command writes to standard output."""
    click.echo(strict_json.dumps(obj))


def say_text(as_json: bool, message: str = "") -> None:
    """A line of a command's human-readable report: standard output, or with ``--json`` standard
    error, so that standard output holds the JSON alone."""
    click.echo(message, err=as_json)


def progress(msg: str) -> None:
    click.echo(msg, err=True)


def build_model(name: str, substeps: int | None) -> Model:
    try:
        return model_by_name(name, **({"substeps": substeps} if substeps else {}))
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None


def eval_options(f):
    """Options shared by every command that flies policies over the controlled set."""
    opts = [
        click.option("--substeps", type=click.IntRange(1, 1000), default=None,
                     help="Integration sub-steps per 1-s step (default: the model's, 10)."),
        click.option("--eval-seed", type=click.IntRange(0, SEED_MAX), default=None,
                     help="Seed of the controlled evaluation set (default: the project's fixed set)."),
        click.option("--trajectories", type=click.IntRange(2), default=1000, show_default=True,
                     help="Trajectories in the evaluation set."),
        click.option("--steps", type=click.IntRange(1), default=120, show_default=True,
                     help="Steps per evaluation trajectory."),
        click.option("--start", default="grid", show_default=True,
                     help="Start positions of the evaluation set's followers: grid (uniform over X²), annulus, or "
                          "disc:R."),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


def make_evaluator(model: Model, eval_seed: int | None, trajectories: int, steps: int, start: str,
                   bank=None):
    from evaluation.evalset import DEFAULT_SEED, make_evalset
    from evaluation.gamma import Evaluator

    try:
        es = make_evalset(seed=DEFAULT_SEED if eval_seed is None else eval_seed, n=trajectories, steps=steps,
                          bank_size=model.roll_loop.trajectories, start=start)
    except ValueError as exc:
        hint = "--start" if str(exc).startswith("start ") else "--trajectories / --steps" \
            if str(exc).startswith(("n ", "steps")) else None
        raise click.BadParameter(str(exc), param_hint=hint) from None
    return Evaluator.build(model, Cost(), es, bank=bank)


def evalset_meta(ev) -> dict[str, Any]:
    es = ev.evalset
    return {"seed": es.seed, "trajectories": es.n, "steps": es.steps, "start": es.start}


def _fail(exc: Exception) -> None:
    raise click.ClickException(str(exc))


