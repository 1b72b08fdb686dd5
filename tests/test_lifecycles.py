"""The two lifecycles as data: each transition table (TRANSITIONS) is its module docstring's table,
and the motion controller follows its table for any sequence of what can happen to it.

1. The docstrings of holocart.firmware.driver.lifecycle and holocart.firmware.controller.lifecycle
   are parsed as text tables (columns split on two or more spaces) and compared with TRANSITIONS
   row by row: the "to" state, the controller's "drivers told" column (in order) and its
   "refused" notes. A row added, dropped, changed or moved in one and not the other fails; edited
   copies of each docstring and table show that the comparison names every such edit.
2. A hypothesis RuleBasedStateMachine drives the controller (tests/rigs.py's ControllerRig) with
   ENABLE / DISABLE / RESET (alone and RESET + ENABLE in one poll), e-stops (alone and right
   after a command in the same poll), any mix of commands, e-stops and twists in one poll (an
   e-stop wins over everything received before it; too many pending commands are dropped), id
   clashes, twists, drivers that fall silent or report FAULT, and waits; once without and once
   with `controller.auto_enable`. The model is TRANSITIONS itself plus what supervision must
   conclude; after every rule the controller's state, fault flags, refused, overridden and
   dropped command counts, outputs and the DriverCommand frames it sent must be the model's (and
   in waits, the ControllerState frames on the wire and `drivers_ok`).
"""

from __future__ import annotations

import re

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from holocart.firmware.controller import lifecycle as controller_lifecycle
from holocart.firmware.controller.lifecycle import (ControllerEvent, ControllerFault, ControllerState, DriverCommand,
                                                    Transition)
from holocart.firmware.driver import lifecycle as driver_lifecycle
from holocart.firmware.driver.lifecycle import DriverEvent, DriverState
from holocart.firmware.controller.node import MAX_PENDING_COMMANDS
from rigs import BROADCAST, CFG, FB_STATE, PROTO, ControllerRig, close_buses, with_controller

# ================================================================================ 1. docstring tables
DRIVER_COLUMNS = ["state", "event", "to", "effect"]
CONTROLLER_COLUMNS = ["state", "event", "to", "drivers told", "notes"]
CONTROLLER_STATE_COLUMNS = ["state", "meaning", "outputs"]
_CELLS = re.compile(r"\s{2,}")


def doc_table(doc: str, columns: list[str]) -> list[list[str]]:
    """The rows (lists of cells) of the text table in `doc` whose header is `columns`: the lines
    after the header up to the first blank line, cells split on runs of two or more spaces."""
    lines = doc.splitlines()
    headers = [i for i, line in enumerate(lines) if _CELLS.split(line.strip()) == columns]
    assert len(headers) == 1, f"{len(headers)} tables with the columns {columns} in the docstring"
    rows = []
    for line in lines[headers[0] + 1:]:
        if not line.strip():
            break
        cells = _CELLS.split(line.strip())
        assert 3 <= len(cells) <= len(columns), f"row {line.strip()!r}: {len(cells)} cells for {columns}"
        rows.append(cells + [""] * (len(columns) - len(cells)))
    assert rows, f"the table {columns} has no rows"
    return rows


def member(enum, name: str, row: list[str]):
    assert name in enum.__members__, f"row {row}: {name!r} is not a {enum.__name__}"
    return enum[name]


def driver_doc_rows(doc: str | None = None) -> list[tuple[tuple[DriverState, DriverEvent], DriverState]]:
    """The driver docstring's table (or `doc`'s) as (state, event) -> state rows."""
    return [((member(DriverState, r[0], r), member(DriverEvent, r[1], r)), member(DriverState, r[2], r))
            for r in doc_table(doc or driver_lifecycle.__doc__, DRIVER_COLUMNS)]


def controller_doc_rows(doc: str | None = None) -> list[tuple[tuple[ControllerState, ControllerEvent], Transition]]:
    """The controller docstring's table (or `doc`'s) as (state, event) -> Transition rows."""
    out = []
    for r in doc_table(doc or controller_lifecycle.__doc__, CONTROLLER_COLUMNS):
        state, event, to, told, notes = r
        drivers = () if told == "-" else tuple(member(DriverCommand, c.strip(), r) for c in told.split(","))
        out.append(((member(ControllerState, state, r), member(ControllerEvent, event, r)),
                    Transition(member(ControllerState, to, r), drivers,
                               refused=re.search(r"\brefused\b", notes) is not None)))
    return out


def table_diff(doc_rows: list, table: dict) -> list[str]:
    """What differs between the docstring's rows and the table in code, one line per difference."""
    keys = [k for k, _ in doc_rows]
    out = [f"row {k[0].name} {k[1].name} is in the docstring {keys.count(k)} times"
           for k in dict.fromkeys(keys) if keys.count(k) > 1]
    doc = dict(doc_rows)
    out += [f"row {k[0].name} {k[1].name} is in TRANSITIONS, not in the docstring" for k in table if k not in doc]
    out += [f"row {k[0].name} {k[1].name} is in the docstring, not in TRANSITIONS" for k in doc if k not in table]
    out += [f"row {k[0].name} {k[1].name}: docstring {doc[k]}, TRANSITIONS {table[k]}"
            for k in doc if k in table and doc[k] != table[k]]
    return out


def test_the_driver_docstring_table_is_its_transition_table():
    assert table_diff(driver_doc_rows(), driver_lifecycle.TRANSITIONS) == []


def test_the_controller_docstring_table_is_its_transition_table():
    """Every row: the state it goes to, the commands the drivers are told, whether it is refused."""
    assert table_diff(controller_doc_rows(), controller_lifecycle.TRANSITIONS) == []


@pytest.mark.parametrize("rows, module", [(driver_doc_rows, driver_lifecycle),
                                          (controller_doc_rows, controller_lifecycle)],
                         ids=["driver", "controller"])
def test_the_docstring_and_the_table_list_their_rows_in_the_same_order(rows, module):
    """So that the two can be read side by side."""
    assert [k for k, _ in rows()] == list(module.TRANSITIONS)


def test_the_controller_docstring_lists_its_states_in_value_order():
    states = [r[0] for r in doc_table(controller_lifecycle.__doc__, CONTROLLER_STATE_COLUMNS)]
    assert states == [s.name for s in sorted(ControllerState)]


def test_the_refused_commands_are_the_rows_marked_refused():
    refused = {s: tuple(e for (st_, e), t in controller_doc_rows() if st_ == s and t.refused)
               for s in ControllerState}
    assert refused == controller_lifecycle.REFUSED
    assert refused[ControllerState.FAULT] == (ControllerEvent.ENABLE, ControllerEvent.TWIST)


# ------------------------------------------- the comparison sees every kind of disagreement
def edit_row(doc: str, columns: list[str], key: tuple[str, str], col: str | None = None, value: str = "",
             drop: bool = False, twice: bool = False) -> str:
    """`doc` with the table row whose state and event cells are `key` edited: cell `col` set to
    `value`, or the row dropped, or the row written twice."""
    lines = doc.splitlines()
    header = next(i for i, line in enumerate(lines) if _CELLS.split(line.strip()) == columns)
    for i in range(header + 1, len(lines)):
        cells = _CELLS.split(lines[i].strip())
        if cells[:2] != list(key):
            continue
        if drop:
            del lines[i]
        elif twice:
            lines.insert(i, lines[i])
        else:
            assert col is not None
            cells += [""] * (len(columns) - len(cells))
            cells[columns.index(col)] = value
            lines[i] = lines[i][:len(lines[i]) - len(lines[i].lstrip())] + "  ".join(cells).rstrip()
        return "\n".join(lines)
    raise AssertionError(f"no row {key} in the table {columns}")


def _ctl(key, **edit):
    return controller_doc_rows(edit_row(controller_lifecycle.__doc__, CONTROLLER_COLUMNS, key, **edit))


def _drv(key, **edit):
    return driver_doc_rows(edit_row(driver_lifecycle.__doc__, DRIVER_COLUMNS, key, **edit))


_CTL, _DRV = controller_lifecycle.TRANSITIONS, driver_lifecycle.TRANSITIONS


@pytest.mark.parametrize("rows, table, found", [
    (lambda: _ctl(("FAULT", "RESET"), col="to", value="FAULT"), _CTL, "row FAULT RESET: docstring"),
    (lambda: _ctl(("FAULT", "RESET"), col="drivers told", value="CLEAR_ERRORS"), _CTL, "row FAULT RESET: docstring"),
    (lambda: _ctl(("FAULT", "RESET"), col="drivers told", value="DISABLE, CLEAR_ERRORS"), _CTL,
     "row FAULT RESET: docstring"),
    (lambda: _ctl(("INACTIVE", "DISABLE"), col="drivers told", value="-"), _CTL, "row INACTIVE DISABLE: docstring"),
    (lambda: _ctl(("FAULT", "ENABLE"), col="notes", value="(counted)"), _CTL, "row FAULT ENABLE: docstring"),
    (lambda: _ctl(("ACTIVE", "FAULT"), col="notes", value="refused"), _CTL, "row ACTIVE FAULT: docstring"),
    (lambda: _ctl(("INACTIVE", "TWIST"), drop=True), _CTL, "row INACTIVE TWIST is in TRANSITIONS, not in the docstring"),
    (lambda: _ctl(("INACTIVE", "TWIST"), col="state", value="ACTIVE"), _CTL,
     "row ACTIVE TWIST is in the docstring, not in TRANSITIONS"),
    (lambda: _ctl(("ACTIVE", "FAULT"), twice=True), _CTL, "row ACTIVE FAULT is in the docstring 2 times"),
    (lambda: controller_doc_rows(), {k: v for k, v in _CTL.items() if k != (ControllerState.ACTIVE, ControllerEvent.RESET)},
     "row ACTIVE RESET is in the docstring, not in TRANSITIONS"),
    (lambda: controller_doc_rows(), {**_CTL, (ControllerState.FAULT, ControllerEvent.RESET): Transition(ControllerState.INACTIVE, (
        DriverCommand.DISABLE, DriverCommand.CLEAR_ERRORS))}, "row FAULT RESET: docstring"),
    (lambda: _drv(("FAULT", "CLEAR_ERRORS"), col="to", value="FAULT"), _DRV, "row FAULT CLEAR_ERRORS: docstring"),
    (lambda: _drv(("ENABLED", "STOPPED"), drop=True), _DRV, "row ENABLED STOPPED is in TRANSITIONS, not in the docstring"),
    (lambda: driver_doc_rows(), {**_DRV, (DriverState.ENABLED, DriverEvent.WATCHDOG_EXPIRED): DriverState.DISABLED},
     "row ENABLED WATCHDOG_EXPIRED: docstring"),
], ids=["ctl-to", "ctl-drivers-fewer", "ctl-drivers-order", "ctl-drivers-none", "ctl-not-refused", "ctl-refused",
        "ctl-row-dropped", "ctl-row-added", "ctl-row-twice", "table-row-dropped", "table-drivers-order", "drv-to",
        "drv-row-dropped", "table-drv-to"])
def test_a_docstring_and_a_table_that_disagree_are_told_apart(rows, table, found):
    """The equality tests above fail on any edit of one side: each edit is named in the diff."""
    diff = table_diff(rows(), table)
    assert any(found in line for line in diff), diff


def test_rows_listed_in_another_order_are_told_apart():
    doc = controller_lifecycle.__doc__
    row = next(line for line in doc.splitlines() if _CELLS.split(line.strip())[:2] == ["INACTIVE", "RESET"])
    lines = edit_row(doc, CONTROLLER_COLUMNS, ("INACTIVE", "RESET"), drop=True).splitlines()
    at = next(i for i, line in enumerate(lines) if _CELLS.split(line.strip())[:2] == ["INACTIVE", "ENABLE"])
    lines.insert(at, row)                       # INACTIVE RESET first
    rows = controller_doc_rows("\n".join(lines))
    assert table_diff(rows, controller_lifecycle.TRANSITIONS) == []          # the same rows ...
    assert [k for k, _ in rows] != list(controller_lifecycle.TRANSITIONS)    # ... in another order


# ================================================================ 2. the controller against its table
TRANSITIONS = controller_lifecycle.TRANSITIONS
_INACTIVE, _ACTIVE, _FAULT = ControllerState.INACTIVE, ControllerState.ACTIVE, ControllerState.FAULT
DCMD_NAME = PROTO.choices("DriverCommand", "command")
DRIVER_FAULT = FB_STATE["FAULT"]
N = len(CFG.wheels)
TICK_S = 1.0 / CFG.controller.loop_rate_hz
#: long enough for every driver to have reported (twice) since anything the controller did
SETTLE_S = 2.5 / CFG.drivers.feedback_rate_hz + 2 * TICK_S
#: long enough for supervision to have judged whatever it must: the timeout, then a report, a tick
JUDGED_S = CFG.controller.feedback_timeout_s + SETTLE_S
SPOOF = PROTO["WheelSetpoints_0"].message({"speed_0": 1.0})   # one of the controller's own frames


class ControllerLifecycle(RuleBasedStateMachine):
    """The motion controller's state, fault flags, refusals and driver commands follow TRANSITIONS.

    Each rule ends with nothing left for supervision to decide: a rule that leaves the
    controller ACTIVE with a faulted driver runs on until the model's DRIVER_ERROR must have
    latched, and a silent driver speaks again before its rule ends."""

    #: controller.auto_enable of the robot
    auto = False

    @initialize()
    def boot(self):
        self.rig = ControllerRig(with_controller(CFG, auto_enable=self.auto))
        self.ctl = self.rig.ctl
        self.state = _INACTIVE
        self.faults = ControllerFault(0)
        self.refused = 0
        self.overridden = 0
        self.dropped = 0
        self.told: list[str] = []        # DriverCommands the controller must have sent since the last check
        self.seen = 0                    # DriverCommand frames already checked
        self.faulted: set[int] = set()   # slots whose driver reports FAULT (until CLEAR_ERRORS)
        self.rig.run(SETTLE_S)

    def teardown(self):
        close_buses()

    # -- the model -----------------------------------------------------------------------------
    def _event(self, event: ControllerEvent) -> None:
        tr = TRANSITIONS.get((self.state, event))
        if tr is None:                   # (a twist while ACTIVE: nothing to decide)
            return
        if tr.refused:
            self.refused += 1
            return
        self._tell(tr.drivers)
        if event == ControllerEvent.RESET and self.state == _FAULT and tr.to != _FAULT:
            self.faults = ControllerFault(0)
        self.state = tr.to

    def _fault(self, flag: ControllerFault) -> None:
        event = ControllerEvent.ID_CLASH if flag == ControllerFault.ID_CLASH else ControllerEvent.FAULT
        tr = TRANSITIONS[(self.state, event)]
        if not self.faults & flag:       # (an id clash tells the drivers once)
            self._tell(tr.drivers)
        self.faults |= flag
        self.state = tr.to

    def _tell(self, commands: tuple[DriverCommand, ...]) -> None:
        self.told += [c.value for c in commands]
        if DriverCommand.CLEAR_ERRORS in commands:
            self.faulted.clear()

    def _judged(self) -> None:
        """ACTIVE with a driver in FAULT: run until supervision must have latched DRIVER_ERROR."""
        if self.state == _ACTIVE and self.faulted:
            self.rig.run(JUDGED_S)
            self._fault(ControllerFault.DRIVER_ERROR)

    # -- rules -----------------------------------------------------------------------------------
    def _command(self, *names: str) -> None:
        """Lifecycle commands in one poll, then one tick."""
        for name in names:
            self.rig.command(name)
        self.rig.run(TICK_S)
        for name in names:
            self._event(ControllerEvent[name])
        self._judged()

    @rule()
    def enable(self):
        self._command("ENABLE")

    @rule()
    def disable(self):
        self._command("DISABLE")

    @rule()
    def reset(self):
        self._command("RESET")

    @rule()
    def reset_and_enable(self):
        """Back to back, as `holocart reset --enable` sends them."""
        self._command("RESET", "ENABLE")

    @rule(how=st.sampled_from(["estop", "estop after a command", "id clash"]),
          name=st.sampled_from(["ENABLE", "DISABLE", "RESET"]))
    def latch(self, how, name):
        """An e-stop (alone, or right after a command in the same poll: it voids the command, which
        never applies nor reaches the drivers), or another node sending one of our frames."""
        if how == "id clash":
            self.rig.bus.inject(SPOOF)
        else:
            if how == "estop after a command":
                self.rig.command(name)
                self.overridden += 1
            self.rig.estop()
        self.rig.run(TICK_S)
        self._fault(ControllerFault.ID_CLASH if how == "id clash" else ControllerFault.ESTOP)

    @rule(frames=st.lists(st.sampled_from(["ENABLE", "DISABLE", "RESET", "ESTOP", "TWIST"]), min_size=1,
                          max_size=MAX_PENDING_COMMANDS + 3))
    def one_poll(self, frames):
        """Lifecycle commands, e-stops and twists in one poll, in this order. Each e-stop latches
        FAULT as it is received and voids every command and twist before it (they never apply nor
        reach the drivers); the commands after the last one apply at the tick through the table,
        in arrival order; more than MAX_PENDING_COMMANDS pending are dropped and counted. (Twists
        come only before an e-stop: where one that stands lands among the commands is not the
        table's to say.)"""
        last = max((i for i, f in enumerate(frames) if f == "ESTOP"), default=-1)
        frames = [f for i, f in enumerate(frames) if f != "TWIST" or i < last]
        pending: list[str] = []
        for f in frames:
            if f == "TWIST":
                self.rig.send_twist(0.3, 0.0, 0.2)
            elif f == "ESTOP":
                self.rig.estop()
                self.overridden += len(pending)
                pending = []
                self._fault(ControllerFault.ESTOP)
            else:
                self.rig.command(f)
                if len(pending) >= MAX_PENDING_COMMANDS:
                    self.dropped += 1
                else:
                    pending.append(f)
        self.rig.run(TICK_S)
        for name in pending:
            self._event(ControllerEvent[name])
        self._judged()

    @rule(vx=st.sampled_from([0.0, 0.3, -0.5]))
    def twist(self, vx):
        self.rig.send_twist(vx, 0.0, 0.2)
        self.rig.run(TICK_S)
        if self.state != _INACTIVE or self.auto:     # (INACTIVE: auto_enable only)
            self._event(ControllerEvent.TWIST)
        self._judged()

    @rule(slot=st.integers(0, N - 1))
    def driver_goes_silent(self, slot):
        """A driver sends nothing for longer than the feedback timeout, then speaks again."""
        self.rig.run(SETTLE_S)           # (every driver reported since any activation)
        self.rig.drv.silent.add(slot)
        self.rig.run(JUDGED_S)
        if self.state == _ACTIVE:
            self._fault(ControllerFault.FEEDBACK_TIMEOUT)
        self.rig.drv.silent.discard(slot)
        self.rig.run(SETTLE_S)

    @rule(slot=st.integers(0, N - 1), error=st.sampled_from([1, 2, 16]))
    def driver_reports_fault(self, slot, error):
        """A driver latches FAULT with an error bit; it stays so until told CLEAR_ERRORS."""
        self.rig.drv.state[slot] = DRIVER_FAULT
        self.rig.drv.error[slot] = error
        self.faulted.add(slot)
        self.rig.run(JUDGED_S)
        if self.state == _ACTIVE:
            self._fault(ControllerFault.DRIVER_ERROR)

    @rule(ms=st.integers(1, 250))
    def wait(self, ms):
        """Nothing happens; every ControllerState frame meanwhile reports the model's state."""
        t0 = self.rig.clock.now()
        self.rig.run(ms / 1000.0)
        for frame in self.rig.drv.decoded("ControllerState"):
            if frame["_t"] > t0 + 1e-9:
                assert (frame["state"], frame["fault"]) == (int(self.state), int(self.faults)), frame
        if ms / 1000.0 >= SETTLE_S:
            ok = sum(1 << i for i in range(N) if i not in self.faulted)
            assert self.ctl.drivers_ok == ok

    # -- checks ----------------------------------------------------------------------------------
    @invariant()
    def follows_the_table(self):
        if not hasattr(self, "rig"):
            return
        c = self.ctl
        assert c.state == self.state
        assert c.fault_bits == int(self.faults), c.faults
        assert c.refused_commands == self.refused
        assert c.commands_overridden == self.overridden
        assert c.commands_dropped == self.dropped
        sent = self.rig.drv.decoded("DriverCommand")
        new, self.seen = sent[self.seen:], len(sent)
        assert all(d["node"] == BROADCAST for d in new)
        assert [DCMD_NAME[d["command"]] for d in new] == self.told
        self.told = []
        if self.state != _ACTIVE:
            assert c.wheel_setpoints == (0.0,) * N and c.wheel_torques == (0.0,) * N
            assert c.cmd_twist == (0.0, 0.0, 0.0)
            _t, speeds, torques = self.rig.drv.setpoints()[-1]
            assert speeds == [0.0] * N and torques == [0.0] * N


class AutoEnabledControllerLifecycle(ControllerLifecycle):
    """The same with controller.auto_enable: a twist activates an INACTIVE controller."""

    auto = True


for _machine in (ControllerLifecycle, AutoEnabledControllerLifecycle):
    _machine.TestCase.settings = settings(max_examples=50, stateful_step_count=30, deadline=None,
                                          suppress_health_check=[HealthCheck.too_slow])
test_the_controller_lifecycle_follows_its_transition_table = ControllerLifecycle.TestCase
test_the_auto_enabled_controller_lifecycle_follows_its_transition_table = AutoEnabledControllerLifecycle.TestCase
