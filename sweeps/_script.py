"""What the ``sweeps/`` scripts share: their common options, start-up and entry point.

A script builds its parser on :func:`parser`, does its work in ``run(args)``, and ends::

    def main(argv=None) -> int:
        return _script.main(parse(), run, argv)


    if __name__ == "__main__":
        _script.run_script("gain_search", main)
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import maic_jax  # noqa: F401  (XLA CPU flag before jax starts)


def parser(
    doc: str, out: str, *, resumable: bool = False, distributed: bool = False
) -> argparse.ArgumentParser:
    """A script's parser, described by the first line of ``doc``, with the options every
    sweep takes (``--full``, ``--duration``, ``--seed``, ``--out``, its default folder
    ``out`` shown in the help, ``--no-plot``), and ``--fresh`` where it is ``resumable``,
    the ``jax.distributed`` options where ``distributed``."""
    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    ap.add_argument("--full", action="store_true", help="the full protocol (default: quick)")
    ap.add_argument("--duration", type=float, default=None, help="seconds (default: protocol)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help=f"output folder (default: {out})")
    ap.add_argument("--no-plot", action="store_true")
    if resumable:
        ap.add_argument("--fresh", action="store_true", help="start over instead of resuming")
    if distributed:
        d = ap.add_argument_group("several processes (jax.distributed)")
        d.add_argument("--coordinator", default=None, help="HOST:PORT of process 0")
        d.add_argument("--num-processes", type=int, default=None)
        d.add_argument("--process-id", type=int, default=None)
    return ap


def main(
    ap: argparse.ArgumentParser,
    run: Callable[[argparse.Namespace], int],
    argv: Sequence[str] | None = None,
) -> int:
    """Parse ``argv``, join the other processes (with the ``distributed`` options; before
    JAX starts its backends), set the float precision, then ``run(args)``."""
    a = ap.parse_args(argv)
    if hasattr(a, "coordinator"):
        from maic_jax import sweep

        sweep.init_distributed(a.coordinator, a.num_processes, a.process_id)
    from maic_jax import precision

    precision.configure()
    return run(a)


def run_script(prog: str, main: Callable[[], int]) -> None:
    """Entry point of a ``sweeps/`` script: bad input (``ValueError``) ends as one line
    ``<prog>: error: ...`` on stderr and exit status 2, before or during the work."""
    try:
        sys.exit(main())
    except ValueError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        sys.exit(2)


def write_json(path: Path, doc: Any) -> None:
    """``doc`` as the library's JSON (NaN as null), one document a file, written atomically
    (a killed script leaves the old file or the new one)."""
    from maic_jax import metrics
    from maic_jax.files import write_text_atomic

    write_text_atomic(path, metrics.to_json(doc) + "\n")


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the file-only Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: Path) -> None:
    """Lay out ``fig``, write it to ``path`` (110 dpi) and close it."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    pyplot().close(fig)
