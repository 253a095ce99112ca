"""`covert reproduce predictors|covert`: the paper's tables and figures from held-out runs.

The two targets live with the stages they measure: `predict.reproduce` (Table IV, Fig. 4) and
`covert.reproduce` (Figs. 5-6 and the allocator frontier). Each exposes
`add_arguments(parser)` and `run(args) -> int`.
"""
from __future__ import annotations

from covert import reproduce as covert_reproduce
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


def run(args) -> int:
    return int(args._target_run(args) or 0)
