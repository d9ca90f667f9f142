"""The paper's reported numbers (Table 1, ``tab:comparison_exp``; Table 2,
``tab:ablation_study``) as data, with lookups.

The numbers live in ``paper_tables.json`` next to this module, transcribed once from the
paper: every value is the string the paper prints (parsed to float here) with its table
label, row and column. The paper's names map to the registry's::

    controllers  IC ic, AIC aic, uAIC uaic, MAIC-GP maic-gp, MAIC-VAE maic-vae, MPC mpc,
                 MAIC-GP-ablated maic-gp-ablated, MAIC-VAE-ablated maic-vae-ablated
    experiments  Vanilla Experiment vanilla, Inertial Experiment inertial,
                 Constraint Experiment constraint, Human disturbances Exp human,
                 Noisy Experiment noisy
    phases       Full Experiment full, Transient transient (0-10 s after each goal switch),
                 Steady-state steady (10-20 s)

Table 2 names no experiment; its MAIC-GP and MAIC-VAE rows equal Table 1's vanilla
full-run cells, so it is read as ``vanilla`` / ``full``. The data file's ``notes`` list the
table's internal inconsistencies (kept as printed), e.g. the human full-run "second lowest"
mark on MAIC-VAE although uAIC's printed RMSE is lower; :func:`paper_ranking` ranks by the
numbers.
"""

from __future__ import annotations

import functools
import json
from importlib import resources
from types import MappingProxyType
from typing import NamedTuple

from maic_jax.reproduce.statistics import CellStats, rank

#: Table 1's controllers, experiments and phases (registry names)
CONTROLLERS: tuple[str, ...] = ("ic", "aic", "uaic", "maic-gp", "maic-vae", "mpc")
EXPERIMENTS: tuple[str, ...] = ("vanilla", "inertial", "constraint", "human", "noisy")
PHASES: tuple[str, ...] = ("full", "transient", "steady")
#: Table 2's (model, ablated model) pairs
ABLATIONS: tuple[tuple[str, str], ...] = (
    ("maic-gp", "maic-gp-ablated"),
    ("maic-vae", "maic-vae-ablated"),
)
METRICS: tuple[str, ...] = ("rmse", "std")

_DATA_FILE = "paper_tables.json"

Key = tuple[str, str, str]  # (controller, experiment, phase)


class PaperCell(NamedTuple):
    """One printed cell: a controller's RMSE and std in one experiment and phase.

    Attributes:
        controller: registry name.
        experiment: scenario name.
        phase: ``full``, ``transient`` or ``steady``.
        rmse: the RMSE [rad].
        std: the std [rad].
        rmse_text: the RMSE as printed.
        std_text: the std as printed.
        table: the table's LaTeX label.
        row: the table row (phase / controller, as printed).
        column: the table column (experiment, as printed).
        mark: the paper's highlight of the RMSE: ``"first"`` (black bold), ``"second"``
            (blue bold) or None.
    """

    controller: str
    experiment: str
    phase: str
    rmse: float
    std: float
    rmse_text: str
    std_text: str
    table: str
    row: str
    column: str
    mark: str | None


class PaperTables(NamedTuple):
    """Both tables, read-only.

    Attributes:
        table1: (controller, experiment, phase) -> :class:`PaperCell`, every cell of
            :data:`CONTROLLERS` x :data:`EXPERIMENTS` x :data:`PHASES`.
        table2: (controller, experiment, phase) -> :class:`PaperCell` for Table 2's rows.
        names: ``controllers`` / ``experiments`` / ``phases`` / ``metrics`` -> the paper's
            printed name -> this package's name.
        sources: ``table1`` / ``table2`` -> description of where the numbers come from.
        notes: ``table1`` / ``table2`` -> remarks on the printed values.
    """

    table1: MappingProxyType
    table2: MappingProxyType
    names: MappingProxyType
    sources: MappingProxyType
    notes: MappingProxyType


def _cells(table: dict) -> dict[Key, PaperCell]:
    out: dict[Key, PaperCell] = {}
    for c in table["cells"]:
        key = (c["controller"], c["experiment"], c["phase"])
        if key in out:
            raise ValueError(f"{_DATA_FILE}: {table['label']} has {key} twice")
        out[key] = PaperCell(
            controller=c["controller"],
            experiment=c["experiment"],
            phase=c["phase"],
            rmse=float(c["rmse"]),
            std=float(c["std"]),
            rmse_text=c["rmse"],
            std_text=c["std"],
            table=table["label"],
            row=c["row"],
            column=c["column"],
            mark=c.get("rmse_mark"),
        )
    return out


@functools.cache
def load_paper_tables() -> PaperTables:
    """The paper's Tables 1 and 2, from the package data file ``paper_tables.json``.

    Returns:
        The :class:`PaperTables` (cached; its mappings are read-only).

    Raises:
        ValueError: when the data file lacks a Table 1 cell or repeats one.
    """
    text = resources.files("maic_jax.reproduce").joinpath(_DATA_FILE).read_text("utf-8")
    raw = json.loads(text)
    t1 = _cells(raw["table1"])
    missing = [
        (c, e, p) for c in CONTROLLERS for e in EXPERIMENTS for p in PHASES if (c, e, p) not in t1
    ]
    if missing:
        raise ValueError(f"{_DATA_FILE}: Table 1 lacks {missing}")
    t2 = _cells(raw["table2"])
    names = {k: MappingProxyType(dict(v)) for k, v in raw["names"].items() if isinstance(v, dict)}
    return PaperTables(
        table1=MappingProxyType(t1),
        table2=MappingProxyType(t2),
        names=MappingProxyType(names),
        sources=MappingProxyType({k: raw[k]["source"] for k in ("table1", "table2")}),
        notes=MappingProxyType({k: tuple(raw[k]["notes"]) for k in ("table1", "table2")}),
    )


def _lookup(table: MappingProxyType, name: str, key: Key) -> PaperCell:
    try:
        return table[key]
    except KeyError:
        raise KeyError(f"{name} has no cell {key}; it has {sorted(table)}") from None


def table1(controller: str, experiment: str, phase: str = "full") -> tuple[float, float]:
    """Table 1's joint goal error of one controller, experiment and phase.

    Args:
        controller: registry name (:data:`CONTROLLERS`).
        experiment: scenario name (:data:`EXPERIMENTS`).
        phase: ``full``, ``transient`` or ``steady``.

    Returns:
        ``(rmse, std)`` in rad, as printed.
    """
    c = _lookup(load_paper_tables().table1, "Table 1", (controller, experiment, phase))
    return c.rmse, c.std


def table2(
    controller: str, experiment: str = "vanilla", phase: str = "full"
) -> tuple[float, float]:
    """Table 2's (ablation study) joint goal error of one controller.

    Args:
        controller: ``maic-gp``, ``maic-gp-ablated``, ``maic-vae`` or ``maic-vae-ablated``.
        experiment: the experiment; Table 2 reports ``vanilla`` only.
        phase: the phase; Table 2 reports ``full`` only.

    Returns:
        ``(rmse, std)`` in rad, as printed.
    """
    c = _lookup(load_paper_tables().table2, "Table 2", (controller, experiment, phase))
    return c.rmse, c.std


def paper_ranking(experiment: str, phase: str = "full", metric: str = "rmse") -> list[str]:
    """Table 1's controllers from best (lowest) to worst in one experiment and phase.

    Args:
        experiment: scenario name.
        phase: ``full``, ``transient`` or ``steady``.
        metric: ``rmse`` or ``std``.

    Returns:
        Registry names, ordered by the printed numbers (not by the paper's bold marks).
    """
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")
    t = load_paper_tables().table1
    return rank({c: getattr(t[(c, experiment, phase)], metric) for c in CONTROLLERS})


def paper_results(metric: str = "rmse", *, ablation: bool = True) -> dict:
    """The paper's numbers in the structure the verdicts read.

    Each printed value ``v`` becomes ``CellStats(v, v, v, n=1, n_failed=0)``: a point with
    no interval (the paper reports none), so "separated intervals" reduces to "different
    values".

    Args:
        metric: ``rmse`` or ``std``.
        ablation: also add Table 2's ablated controllers (``vanilla`` / ``full``).

    Returns:
        ``results[controller][experiment][phase] -> CellStats``.
    """
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")
    tabs = load_paper_tables()
    cells = list(tabs.table1.values())
    if ablation:
        cells += [c for k, c in tabs.table2.items() if k not in tabs.table1]
    out: dict = {}
    for c in cells:
        v = getattr(c, metric)
        out.setdefault(c.controller, {}).setdefault(c.experiment, {})[c.phase] = CellStats(
            v, v, v, 1, 0
        )
    return out
