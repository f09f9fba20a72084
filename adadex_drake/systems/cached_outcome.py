"""A computation of a System's inputs, kept in the Context's cache with the error that stopped it.

Learned systems are expensive (a network pass, an IK) and may fail on bad input; the result and the reason
of a failure must live in the Context, not on the System, so two contexts of one diagram (or a `Clone`)
never see each other's values. `declare_outcome_cache` declares a Drake cache entry that depends only on
the given input ports and holds an `Outcome`: the value, or the failure's value and why ("" when it
worked). Output ports then read it with `prerequisites_of_calc={entry.ticket()}`.
"""

from dataclasses import dataclass
from typing import Any, Callable

from pydrake.common.value import AbstractValue, Value
from pydrake.systems.framework import ValueProducer

__all__ = ["Outcome", "declare_error_output_port", "declare_outcome_cache"]


@dataclass(frozen=True)
class Outcome:
    """value: the computed value (the failure value when `error` is not ""); error: why it failed."""

    value: Any
    error: str = ""


def declare_outcome_cache(system, description: str, input_ports, calc: Callable, failed: Callable[[], Any],
                          *, errors: tuple = (ValueError, RuntimeError)):
    """Declares on `system` a cache entry of `Outcome(calc(context))` that depends on `input_ports` only.

    calc(context) -> value; an exception of `errors` (torch raises RuntimeError) gives
    `Outcome(failed(), "<SystemType>: <message>")`. Returns the CacheEntry (`.Eval(context)` -> Outcome).
    """
    name = type(system).__name__

    def compute(context, value):
        try:
            value.set_value(Outcome(calc(context)))
        except errors as e:
            value.set_value(Outcome(failed(), f"{name}: {e}"))

    tickets = {system.input_port_ticket(p.get_index()) for p in input_ports}
    return system.DeclareCacheEntry(
        description, ValueProducer(allocate=Value[object](Outcome(failed(), "not computed")).Clone, calc=compute),
        tickets)


def declare_error_output_port(system, name: str, outcome):
    """Declares on `system` an abstract str output `name` that reads the cached `outcome`'s error ("" when
    the computation worked); returns the port."""
    return system.DeclareAbstractOutputPort(
        name, lambda: AbstractValue.Make(""), lambda context, out: out.set_value(outcome.Eval(context).error),
        prerequisites_of_calc={outcome.ticket()})
