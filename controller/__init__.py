"""Pure numerics of fjr-hil: the BSS operator, the paper's controller, the fuzzy baseline, signals.

No I/O, sockets, threads, files or wall clock in this package. See docs/controller.md.
"""

from controller.bss import BssOperator, BssRegressor, paper_basis, phillips_basis, stancu_nodes
from controller.core import Controller, Diagnostics, Measurement, make_controller
from controller.errors import (
    ControllerError,
    ControllerInputError,
    OperatorParameterError,
    UnknownSignalError,
)
from controller.fuzzy import FuzzyBasis
from controller.params import (
    AdaptationParams,
    AuxiliaryGains,
    BacksteppingGains,
    BssParams,
    CommandFilterParams,
    ControllerParams,
    FuzzyInputSet,
    FuzzyParams,
    RegressorArgumentParams,
)
from controller.qcalculus import q_binomial, q_factorial, q_integer
from controller.signals import Disturbance, get_disturbance, get_reference, get_signal

__all__ = [
    "AdaptationParams",
    "AuxiliaryGains",
    "BacksteppingGains",
    "BssOperator",
    "BssParams",
    "BssRegressor",
    "CommandFilterParams",
    "Controller",
    "ControllerError",
    "ControllerInputError",
    "ControllerParams",
    "Diagnostics",
    "Disturbance",
    "FuzzyBasis",
    "FuzzyInputSet",
    "FuzzyParams",
    "Measurement",
    "OperatorParameterError",
    "RegressorArgumentParams",
    "UnknownSignalError",
    "get_disturbance",
    "get_reference",
    "get_signal",
    "make_controller",
    "paper_basis",
    "phillips_basis",
    "q_binomial",
    "q_factorial",
    "q_integer",
    "stancu_nodes",
]
