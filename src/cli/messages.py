"""Messages for people: notes instead of Python warnings, and the estimate's summary line.

The library reports things worth knowing but not fatal (a GNSS sigma floored, epochs dropped
by preprocessing, ...) as Python warnings (``PreprocessWarning`` and friends), so API users
can filter or escalate them. On the command line each becomes one line on stderr,
``gnssmocap COMMAND: note: MESSAGE``, without the source line Python would print;
``GNSSMOCAP_DEBUG=1`` keeps Python's own format (file, line, category).
"""

from __future__ import annotations

import contextlib
import math
import sys
import warnings
from typing import Iterator


def note_line(command: str, message: object) -> str:
    """One line for a warning's message (newlines and repeated blanks folded)."""
    text = " ".join(str(message).split())
    return f"gnssmocap {command}: note: {text}"


@contextlib.contextmanager
def warnings_as_notes(command: str, debug: bool) -> Iterator[None]:
    """Within the block, every warning shown is one ``note:`` line on stderr (see module doc).

    Python's warning filters still decide *whether* a warning is shown (once per place, by
    default); only *how* it looks changes. The previous hook is restored on exit.
    """
    if debug:
        yield
        return

    def show(message, category, filename, lineno, file=None, line=None) -> None:  # noqa: ARG001
        stream = file if file is not None else sys.stderr
        try:
            stream.write(note_line(command, message) + "\n")
        except (OSError, ValueError):  # a closed stderr: nothing to tell
            pass

    with warnings.catch_warnings():
        warnings.showwarning = show
        yield


def _num(value: float, fmt: str, unit: str = "") -> str:
    """``value`` formatted, or ``n/a`` when it is not a finite number."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return "n/a"
    return format(v, fmt) + unit if math.isfinite(v) else "n/a"


def estimate_summary(est, output: str) -> str:
    """The one line ``gnssmocap estimate`` prints when it is done.

    The smoother: IPOPT's status, iteration count (the same count its progress line ends
    on), timings and the cost. The filter has no single cost or iteration count: it says its
    steps, the solver iterations summed over the steps, and the time spent in function
    evaluations / linear algebra summed over the steps.
    """
    st = est.stats
    cal = (st.extra or {}).get("filter_calibration")
    # the filter with filter_calibrate_s: its build includes the calibrating smoothers
    of_which = f" of which calibration {_num(cal.get('catch_up_s'), '.1f', ' s')}" if cal else ""
    times = (f"{_num(st.wall_s, '.1f', ' s')} (build {_num(st.build_s, '.1f', ' s')}{of_which}, "
             f"functions {_num(st.t_function_s, '.1f', ' s')}, "
             f"linear algebra {_num(st.t_linear_algebra_s, '.1f', ' s')})")  # fmt: skip
    viol = f"max constraint violation {_num(st.max_violation, '.2e')}"
    if est.solver == "filter":
        extra = st.extra or {}
        steps = extra.get("steps", len(est.t_s))
        return (f"filter: {st.status} after {steps} steps ({st.iterations} solver iterations in all, "
                f"median {_num(extra.get('median_iterations'), 'g')} per step), {times}; {viol} -> {output}")  # fmt: skip
    return (f"{est.solver}: {st.status} after {st.iterations} iterations, {times}; "
            f"cost {_num(st.cost, '.4g')}, {viol} -> {output}")  # fmt: skip
