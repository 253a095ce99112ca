"""`covert reproduce predictors|covert`: the paper's tables and figures from held-out runs.

The two targets live with the stages they measure: `predict.reproduce` (Table IV, Fig. 4) and
`covert.reproduce` (Figs. 5-6 and the allocator frontier). Each exposes
`add_arguments(parser)` and `run(args) -> int`.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

from covert import reproduce as covert_reproduce
from covert.cu.commands import check_writable_file
from predict import reproduce as predict_reproduce

NAME = "reproduce"
HELP = "reproduce the paper's tables and figures on held-out runs (predictors | covert)"

_TARGETS = {
    "predictors": (predict_reproduce, "Table IV and Fig. 4: prediction error of every method"),
    "covert": (covert_reproduce, "Figs. 5-6 and the allocator frontier: P_det and used power"),
}


def add_arguments(parser) -> None:
    sub = parser.add_subparsers(dest="target", metavar="TARGET", required=True)
    for name, (mod, help_) in _TARGETS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        mod.add_arguments(p)
        p.set_defaults(_target_run=mod.run)


def _check_outputs(args) -> None:
    """Before any simulation: --json can be written, --plots is (or can become) a writable folder,
    --sigma is a finite number >= 0 (one-line ValueError)."""
    sigma = getattr(args, "sigma", None)
    if sigma is not None and not (math.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"--sigma must be a finite number >= 0 m, got {sigma}")
    js = getattr(args, "json", None)
    if js:
        check_writable_file(js, "--json")
    plots = getattr(args, "plots", None)
    if plots:
        d = Path(plots)
        try:
            if d.exists() and not d.is_dir():
                raise NotADirectoryError(20, "is a file, expected a folder")
            os.makedirs(d, exist_ok=True)
            if not os.access(d, os.W_OK):
                raise PermissionError(13, "the folder is not writable")
        except OSError as e:
            raise ValueError(f"--plots {str(plots)!r}: cannot write figures there ({e.strerror or e})") from None


def run(args) -> int:
    _check_outputs(args)
    return int(args._target_run(args) or 0)
