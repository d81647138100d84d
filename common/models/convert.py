"""Conversion to python-control objects (imported lazily: it is slow to import)."""

from __future__ import annotations

from common.controllers import DiscreteTF
from common.errors import ValidationError
from common.models.linear import StateSpaceModel

__all__ = ["from_control", "to_control_ss", "to_control_tf"]


def to_control_ss(obj: StateSpaceModel | DiscreteTF):
    """A ``control.StateSpace`` (``dt`` 0 for continuous, ``dt_s`` for discrete)."""
    import control

    if isinstance(obj, DiscreteTF):
        return control.ss(*obj.as_ss(), obj.dt_s)
    return control.ss(obj.A, obj.B, obj.C, obj.D, 0 if obj.dt_s is None else obj.dt_s)


def to_control_tf(obj: StateSpaceModel | DiscreteTF):
    """A ``control.TransferFunction`` (MIMO for a multi-output model)."""
    import control

    if isinstance(obj, DiscreteTF):
        return control.tf(list(obj.num), list(obj.den), obj.dt_s)
    return control.ss2tf(to_control_ss(obj))


def from_control(sys) -> StateSpaceModel | DiscreteTF:
    """Inverse of the above: a SISO discrete TF becomes a DiscreteTF, anything else a model."""
    import control

    if isinstance(sys, control.TransferFunction) and sys.ninputs == 1 and sys.noutputs == 1:
        if sys.dt is True or not sys.dt:
            raise ValidationError(
                f"only a discrete transfer function with a numeric dt converts (dt {sys.dt})"
            )
        return DiscreteTF(tuple(sys.num[0][0]), tuple(sys.den[0][0]), 1.0 / sys.dt)
    ss = control.ss(sys)
    dt = None if not ss.dt or ss.dt is True else float(ss.dt)
    return StateSpaceModel(ss.A, ss.B, ss.C, ss.D, dt)
