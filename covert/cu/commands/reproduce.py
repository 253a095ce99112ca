"""`covert reproduce predictors|covert`: the paper's tables and figures from held-out runs.

The two targets live with the stages they measure: `predict.reproduce` (Table IV, Fig. 4) and
`covert.reproduce` (Figs. 5-6 and the allocator frontier). Each exposes
`add_arguments(parser)` and `run(args) -> int`.
"""
from __future__ import annotations

import importlib

NAME = "reproduce"
HELP = "reproduce the paper's tables and figures on held-out runs (predictors | covert)"

_TARGETS = {
    "predictors": ("predict.reproduce", "Table IV and Fig. 4: prediction error of every method"),
    "covert": ("covert.reproduce", "Figs. 5-6 and the allocator frontier: P_det and used power"),
}


def add_arguments(parser) -> None:
    sub = parser.add_subparsers(dest="target", metavar="TARGET", required=True)
    for name, (module, help_) in _TARGETS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        try:
            mod = importlib.import_module(module)
        except ImportError as e:  # the stage is not built in this checkout
            p.set_defaults(_target_error=f"{module} cannot be imported: {e}")
            continue
        mod.add_arguments(p)
        p.set_defaults(_target_run=mod.run)


def run(args) -> int:
    if getattr(args, "_target_error", None):
        raise RuntimeError(args._target_error)
    return int(args._target_run(args) or 0)
