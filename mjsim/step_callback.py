"""A control period's physics steps as one ``mj_step(m, d, nstep)`` call.

The compiled flight law (:mod:`controllers.flight_compiled`) runs as
MuJoCo's control callback (``mjcb_control``), a numba ``cfunc`` called from
C at every step, so the physics steps of a period need no Python. At each
step the callback does what :class:`mjsim.control_period.ControlPeriod`'s
Python loop does, in the same order and with the same compiled law, so the
trajectory and every count are bit for bit those of that loop
(tests/test_control_period.py):

1. the rotor thrusts from the held reference and the state into
   ``data.ctrl``, and the clip count added up;
2. ``data.ctrl`` into the ctrl log, when there is one;
3. the hardpoints' xy of the state the step starts from (``site_xpos``);
4. contact onsets between moving geoms (vehicles, booms) and obstacles, read
   from ``data.contact[:ncon]`` (the contacts of that state).

mj_step calls the callback after the position and velocity stages (collision
detection included) of the state it starts from, which is what the Python
loop reads after each step. mj_step2 does not call it, so the first step of
a period, which finishes the caller's mj_step1, calls the same compiled step
function from Python before mj_step2 (:meth:`PeriodCallback.run`).

Context passing. The callback is compiled once per process, with the address
of a one-slot array, :data:`_ACTIVE`, baked in: the slot holds the address of
the running period's context (0 when no period runs), an int64 array of
:data:`CONTEXT_SIZE` entries (the ``X_*`` constants) with the addresses and
sizes of the arrays a run's step reads and writes, and its counters.
:class:`PeriodCallback` fills it once per run, after checking every size and
index (the compiled code checks none), and keeps the arrays alive.

Reading mjData. ``ncon`` and the ``contact`` pointer are read from the mjData
struct at byte offsets found once per process (:func:`mjdata_layout`):
``ncon`` is the field after the ``timer`` array, whose address the bindings
expose; ``contact`` is a member of the block of pointer fields that starts
at ``qpos``, located from the pointers' values (``data.qpos.ctypes.data``,
...) and MuJoCo's own field order (``mujoco.introspect``). Both are verified
on a probe model with 0, 1, 2 and 3 contacts, and again on each run's data.

Safety. The callback is process-global. :func:`installed` sets it for a
``with`` block and restores the previous one on exit, exceptions included
(setting it costs ~5 us, so a run installs it once, not per period). It
acts only while a period runs (:meth:`PeriodCallback.run`, or a period that
:mod:`mjsim.fused_sample` starts from compiled code through
:func:`active_slot`) and only on that run's mjData; any other mj_forward or
mj_step in the process meanwhile (another MjData, the period's own
mj_step1) sees a callback that does nothing. One period runs at a time per
process (a second :meth:`PeriodCallback.run` raises; the fused samples
leave the sample to Python while a period is active).

Not exact: a period in which MuJoCo resets the data after a bad acceleration
(mj_checkAcc calls mj_forward, hence the callback, once more) logs that
period's counts differently from the Python loop. The run is flagged unstable
and stops after that period either way, and its logged samples are those
before it.
"""

from __future__ import annotations

import ctypes
import functools
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import mujoco
import numpy as np

from controllers.flight_compiled import (
    COMPILED_AVAILABLE,
    CONSTANTS_SIZE,
    REFERENCE_COLUMNS,
    FlightLawArguments,
    compiled_flight_law,
)

CALLBACK_AVAILABLE = COMPILED_AVAILABLE
"""True when the callback can be compiled (numba installed and jitting)."""

# Entries of a run's context array, int64, shape (CONTEXT_SIZE,). Addresses
# are of C-contiguous arrays; shapes in brackets; [N] vehicles, [P] points.
X_DATA = 0             # the mjData* the callback steers
X_QPOS, X_NQ = 1, 2    # data.qpos (nq,) float64 [m, -]
X_QVEL, X_NV = 3, 4    # data.qvel (nv,) float64 [m/s, rad/s]
X_INDEX, X_N = 5, 6    # flight-law index (13, N) int64 (flight_law's ``index``)
X_REFERENCE = 7        # held reference (N, REFERENCE_COLUMNS) float64
X_CONSTANTS = 8        # law constants (CONSTANTS_SIZE,) float64
X_THRUSTS = 9          # rotor thrusts out (N, 4) float64 [N], a view of data.ctrl
X_CTRL, X_NU = 10, 11  # data.ctrl (nu,) float64
X_CTRL_LOG, X_LOG_ROWS = 12, 13  # ctrl log (rows, nu) float64, or 0
X_SITE_XPOS = 14       # data.site_xpos (nsite, 3) float64 [m]
X_SITES, X_POINTS = 15, 16       # hardpoint site ids (P,) int64
X_PERIOD_XY, X_SUBSTEPS = 17, 18  # per-step xy out (substeps, P, 2) float64 [m]
X_NCON = 19            # address of data->ncon (int32)
X_CONTACT = 20         # address of the field data->contact (this step's mjContact*)
X_CONTACT_SIZE, X_CONTACT_GEOM = 21, 22  # sizeof(mjContact), offset of geom[2] in it
X_NGEOM = 23
X_MOVING_SLOT = 24     # (ngeom,) int64: slot of a moving geom, else -1
X_OBSTACLE_SLOT = 25   # (ngeom,) int64: slot of an obstacle geom, else -1
X_OBSTACLES = 26       # number of obstacle slots
X_LAST_TOUCH = 27      # (moving slots, obstacle slots) int64: last step the pair touched
X_STEP_IN_PERIOD = 28  # counter: steps taken in the running period
X_STEPS = 29           # counter: steps taken in the run
X_SATURATED = 30       # counter: rotor commands clipped (rotors x steps)
X_CONTACT_EVENTS = 31  # counter: contact onsets
CONTEXT_SIZE = 32

_NEVER = -2
"""X_LAST_TOUCH entry of a pair that never touched (not the step before step 0)."""

_ACTIVE = np.zeros(1, dtype=np.int64)
"""The running period's context address, 0 when none runs; its own address
is compiled into the callback, so the array lives as long as the process."""


def active_slot() -> np.ndarray:
    """The one-slot array that holds the running period's context address
    (0: none runs), for compiled callers that start periods themselves
    (:mod:`mjsim.fused_sample`); whoever sets it clears it."""
    return _ACTIVE


@dataclass(frozen=True)
class MjDataLayout:
    """Where the callback finds the contacts in MuJoCo's structs [bytes].

    Attributes:
        ncon_offset: offset of ``int ncon`` in mjData.
        contact_offset: offset of the ``mjContact* contact`` field in mjData.
        contact_size: ``sizeof(mjContact)``.
        contact_geom_offset: offset of ``int geom[2]`` in mjContact.
        time_offset: offset of ``mjtNum time`` in mjData (the simulation time
            [s], which :mod:`mjsim.fused_sample` logs from compiled code).
    """

    ncon_offset: int
    contact_offset: int
    contact_size: int
    contact_geom_offset: int
    time_offset: int

    def check(self, data: mujoco.MjData) -> None:
        """Raise RuntimeError unless ``data``'s ncon and contact pointer are
        where this layout says (the contact pointer only when ncon > 0)."""
        ncon = ctypes.c_int32.from_address(data._address + self.ncon_offset).value
        if ncon != data.ncon:
            raise RuntimeError(f"mjData layout: ncon read as {ncon}, MuJoCo says {data.ncon}")
        time = ctypes.c_double.from_address(data._address + self.time_offset).value
        if time != data.time:
            raise RuntimeError(f"mjData layout: time read as {time}, MuJoCo says {data.time}")
        if data.ncon:
            pointer = ctypes.c_uint64.from_address(data._address + self.contact_offset).value
            if pointer != data.contact.dist.ctypes.data:
                raise RuntimeError("mjData layout: the contact pointer is not where expected")
            geom = data.contact.geom
            if (geom.ctypes.data - pointer != self.contact_geom_offset
                    or geom.strides[0] != self.contact_size):
                raise RuntimeError("mjData layout: mjContact.geom is not where expected")


_PROBE_XML = """
<mujoco>
  <worldbody>
    <geom type="plane" size="1 1 0.1"/>
    <site name="probe"/>
    <body pos="-0.5 0 1"><freejoint/><geom type="sphere" size="0.1"/></body>
    <body pos="0 0 1"><freejoint/><geom type="sphere" size="0.1"/></body>
    <body pos="0.5 0 1"><freejoint/><geom type="sphere" size="0.1"/></body>
  </worldbody>
  <keyframe>
    <key qpos="-0.5 0 1 1 0 0 0  0 0 1 1 0 0 0  0.5 0 1 1 0 0 0"/>
    <key qpos="-0.5 0 0.05 1 0 0 0  0 0 1 1 0 0 0  0.5 0 1 1 0 0 0"/>
    <key qpos="-0.5 0 0.05 1 0 0 0  0 0 0.05 1 0 0 0  0.5 0 1 1 0 0 0"/>
    <key qpos="-0.5 0 0.05 1 0 0 0  0 0 0.05 1 0 0 0  0.5 0 0.05 1 0 0 0"/>
  </keyframe>
</mujoco>
"""
"""Three spheres over a plane; keyframe i has i of them in contact."""

_LAYOUT_ANCHORS = ("qpos", "qvel", "xpos", "site_xpos")
"""Pointer fields of mjData whose values locate the pointer block."""

_SCAN_BYTES = 512
"""How far past ``ncon`` the pointer block's start is searched for: the
fields between them take 136 bytes in MuJoCo 4.1, and every read stays
inside the struct (whose pointer block alone is ~1.4 kB)."""


@functools.cache
def mjdata_layout() -> MjDataLayout:
    """The offsets of :class:`MjDataLayout`, found and verified once per process.

    Raises:
        RuntimeError: if MuJoCo's structs are not laid out as this expects
            (the fast path must then not run; the error says what differs).
    """
    from mujoco.introspect import structs as mj_structs  # MuJoCo's own field list

    declared = mj_structs.STRUCTS["mjData"].fields
    fields = [f.name for f in declared]
    kinds = {f.name: type(f.type).__name__ for f in declared}
    if fields[fields.index("timer") + 1] != "ncon":
        raise RuntimeError("mjData layout: ncon does not follow timer")
    first, last = fields.index("qpos"), fields.index("contact")
    if any(kinds[name] != "PointerType" for name in fields[first:last + 1]):
        raise RuntimeError("mjData layout: qpos .. contact are not all pointers")
    model = mujoco.MjModel.from_xml_string(_PROBE_XML)
    data = mujoco.MjData(model)
    timer = data.timer.duration
    ncon_offset = timer.ctypes.data + timer.size * timer.strides[0] - data._address
    # The pointer block's start: the one offset where every anchor's value sits.
    anchors = [(8 * (fields.index(name) - first), getattr(data, name).ctypes.data)
               for name in _LAYOUT_ANCHORS]
    aligned = (ncon_offset + 4 + 7) // 8 * 8  # the first pointer-aligned offset past ncon
    starts = [offset for offset in range(aligned, ncon_offset + _SCAN_BYTES, 8)
              if all(ctypes.c_uint64.from_address(data._address + offset + shift).value
                     == address for shift, address in anchors)]
    if len(starts) != 1:
        raise RuntimeError(f"mjData layout: {len(starts)} candidates for the qpos field")
    # time: the one double between ncon and the pointer block that follows two probe values.
    time_offsets = set(range(aligned, starts[0], 8))
    for probe in (1234.5678125, -0.000244140625):
        data.time = probe
        time_offsets = {offset for offset in time_offsets
                        if ctypes.c_double.from_address(data._address + offset).value == probe}
    if len(time_offsets) != 1:
        raise RuntimeError(f"mjData layout: {len(time_offsets)} candidates for the time field")
    mujoco.mj_resetDataKeyframe(model, data, 3)
    mujoco.mj_forward(model, data)
    if data.ncon != 3:
        raise RuntimeError(f"mjData layout: the probe has {data.ncon} contacts, not 3")
    contact = data.contact
    layout = MjDataLayout(
        ncon_offset=ncon_offset, contact_offset=starts[0] + 8 * (last - first),
        contact_size=contact.geom.strides[0],
        contact_geom_offset=contact.geom.ctypes.data - contact.dist.ctypes.data,
        time_offset=time_offsets.pop())
    for key in range(model.nkey):  # ncon 0, 1, 2, 3
        mujoco.mj_resetDataKeyframe(model, data, key)
        mujoco.mj_forward(model, data)
        if data.ncon != key:
            raise RuntimeError(f"mjData layout: probe keyframe {key} has {data.ncon} contacts")
        layout.check(data)
    return layout


@functools.cache
def callback_unsupported() -> str | None:
    """Why the callback cannot run in this process (no numba, or an mjData
    layout this module does not know), or None when it can."""
    if not CALLBACK_AVAILABLE:
        return "the control callback needs numba (the [fast] extra)"
    try:
        mjdata_layout()
    except (RuntimeError, ImportError, KeyError, ValueError) as error:
        return str(error)
    return None


if CALLBACK_AVAILABLE:
    import numba
    from llvmlite import ir
    from numba import types
    from numba.extending import intrinsic

    from controllers.compiled import float64_at as _float64_at
    from controllers.compiled import int32_at as _int32_at
    from controllers.compiled import int64_at as _int64_at

    @intrinsic
    def _address_of(typingctx, pointer):
        """A pointer's address as int64 (the callback's mjData*)."""
        if not isinstance(pointer, (types.RawPointer, types.CPointer)):
            return None

        def codegen(context, builder, signature, args):
            return builder.ptrtoint(args[0], ir.IntType(64))

        return types.int64(pointer), codegen

    _ACTIVE_ADDRESS = _ACTIVE.ctypes.data

    @numba.njit(error_model="numpy")
    def _contact_onsets(ctx: np.ndarray, step: int) -> int:
        """Pairs (moving, obstacle) touching at ``step`` that did not at
        ``step - 1`` (each counted once, however many contacts it has)."""
        ncon = _int32_at(ctx[X_NCON])[0]
        if ncon <= 0:
            return 0
        contacts = _int64_at(ctx[X_CONTACT])[0]
        ngeom, obstacles = ctx[X_NGEOM], ctx[X_OBSTACLES]
        moving_slot = numba.carray(_int64_at(ctx[X_MOVING_SLOT]), ngeom)
        obstacle_slot = numba.carray(_int64_at(ctx[X_OBSTACLE_SLOT]), ngeom)
        last_touch = _int64_at(ctx[X_LAST_TOUCH])
        size, geom_offset = ctx[X_CONTACT_SIZE], ctx[X_CONTACT_GEOM]
        onsets = 0
        for c in range(ncon):
            geom = _int32_at(contacts + c * size + geom_offset)
            a, b = np.int64(geom[0]), np.int64(geom[1])
            if a < 0 or b < 0 or a >= ngeom or b >= ngeom:  # flex contacts: -1
                continue
            if obstacle_slot[a] >= 0 and moving_slot[b] >= 0:
                pair = moving_slot[b] * obstacles + obstacle_slot[a]
            elif obstacle_slot[b] >= 0 and moving_slot[a] >= 0:
                pair = moving_slot[a] * obstacles + obstacle_slot[b]
            else:
                continue
            if last_touch[pair] == step:  # another contact of a pair already seen
                continue
            if last_touch[pair] != step - 1:
                onsets += 1
            last_touch[pair] = step
        return onsets

    @numba.njit(error_model="numpy")
    def control_step(context_address: int, data_address: int) -> None:
        """One physics step's work (module docstring, 1.-4.) on the context at
        ``context_address``, if ``data_address`` is its mjData; else nothing."""
        ctx = numba.carray(_int64_at(context_address), CONTEXT_SIZE)
        if ctx[X_DATA] != data_address:
            return
        n = ctx[X_N]
        qpos = numba.carray(_float64_at(ctx[X_QPOS]), ctx[X_NQ])
        qvel = numba.carray(_float64_at(ctx[X_QVEL]), ctx[X_NV])
        index = numba.carray(_int64_at(ctx[X_INDEX]), (13, n))
        reference = numba.carray(_float64_at(ctx[X_REFERENCE]), (n, REFERENCE_COLUMNS))
        constants = numba.carray(_float64_at(ctx[X_CONSTANTS]), CONSTANTS_SIZE)
        thrusts = numba.carray(_float64_at(ctx[X_THRUSTS]), (n, 4))
        ctx[X_SATURATED] += compiled_flight_law(qpos, qvel, index, reference, constants,
                                                thrusts)
        step = ctx[X_STEPS]
        nu = ctx[X_NU]
        if ctx[X_CTRL_LOG] != 0 and step < ctx[X_LOG_ROWS]:
            ctrl, row = _float64_at(ctx[X_CTRL]), _float64_at(ctx[X_CTRL_LOG] + 8 * step * nu)
            for i in range(nu):  # a loop: a slice assignment takes numba ~4 s to compile
                row[i] = ctrl[i]
        j = ctx[X_STEP_IN_PERIOD]
        if j < ctx[X_SUBSTEPS]:
            points = ctx[X_POINTS]
            sites = numba.carray(_int64_at(ctx[X_SITES]), points)
            xy = numba.carray(_float64_at(ctx[X_PERIOD_XY] + 16 * j * points), (points, 2))
            for i in range(points):
                position = _float64_at(ctx[X_SITE_XPOS] + 24 * sites[i])
                xy[i, 0], xy[i, 1] = position[0], position[1]
        ctx[X_CONTACT_EVENTS] += _contact_onsets(ctx, step)
        ctx[X_STEPS] = step + 1
        ctx[X_STEP_IN_PERIOD] = j + 1


@functools.cache
def compiled_callback() -> ctypes._CFuncPtr:
    """The control callback, ``void (const mjModel*, mjData*)``, as the ctypes
    object ``mujoco.set_mjcb_control`` takes; compiled on the first call of a
    process (~2 s; not cached on disk: it embeds this process's address of
    :data:`_ACTIVE`), with :func:`control_step` and the layout check.

    Raises:
        RuntimeError: where :func:`callback_unsupported` gives a reason.
    """
    reason = callback_unsupported()
    if reason is not None:
        raise RuntimeError(reason)

    idle = np.zeros(CONTEXT_SIZE, dtype=np.int64)  # X_DATA 0: the call returns at once
    control_step(idle.ctypes.data, 1)  # compiles control_step for (int64, int64)

    @numba.cfunc(types.void(types.voidptr, types.voidptr), error_model="numpy")
    def control_callback(model, data):
        active = _int64_at(_ACTIVE_ADDRESS)[0]
        if active != 0:
            control_step(active, _address_of(data))

    return control_callback.ctypes


@contextmanager
def installed() -> Iterator[None]:
    """MuJoCo's control callback set to :func:`compiled_callback` for the
    ``with`` block; the previous one (a Python callable, a ctypes pointer or
    None) is restored on exit, also on an exception."""
    callback = compiled_callback()
    previous = mujoco.get_mjcb_control()
    mujoco.set_mjcb_control(callback)
    try:
        yield
    finally:
        _ACTIVE[0] = 0
        mujoco.set_mjcb_control(previous)


class ContactSlots:
    """The counted geoms in compact slots, and when each (moving, obstacle)
    pair last touched: the contact tracker's arrays in a context.

    Args:
        ngeom: geoms in the model.
        obstacle_geoms, moving_geoms: disjoint geom ids in [0, ngeom).

    Raises:
        ValueError: for ids out of range or in both sets.
    """

    def __init__(self, ngeom: int, obstacle_geoms: set[int], moving_geoms: set[int]) -> None:
        moving, obstacles = sorted(moving_geoms), sorted(obstacle_geoms)
        if set(moving) & set(obstacles) or not all(0 <= g < ngeom for g in moving + obstacles):
            raise ValueError("ContactSlots: moving and obstacle geoms must be disjoint ids "
                             f"in [0, {ngeom})")
        self.ngeom, self.obstacles = ngeom, len(obstacles)
        self.moving_slot = np.full(ngeom, -1, dtype=np.int64)
        self.moving_slot[moving] = np.arange(len(moving))
        self.obstacle_slot = np.full(ngeom, -1, dtype=np.int64)
        self.obstacle_slot[obstacles] = np.arange(len(obstacles))
        self.last_touch = np.full(max(len(moving) * len(obstacles), 1), _NEVER, dtype=np.int64)
        """Step at which each pair (moving slot x obstacles + obstacle slot) last touched."""

    def fill(self, ctx: np.ndarray) -> None:
        """Write the X_NGEOM .. X_LAST_TOUCH entries of ``ctx`` (the caller keeps self alive)."""
        ctx[X_NGEOM], ctx[X_OBSTACLES] = self.ngeom, self.obstacles
        ctx[X_MOVING_SLOT] = self.moving_slot.ctypes.data
        ctx[X_OBSTACLE_SLOT] = self.obstacle_slot.ctypes.data
        ctx[X_LAST_TOUCH] = self.last_touch.ctypes.data


def c_array_address(array: np.ndarray, name: str, shape: tuple[int, ...],
                    dtype: type = np.float64, owner: str = "PeriodCallback") -> int:
    """``array``'s address after checking it is C-contiguous with ``shape`` and
    ``dtype`` (compiled code that reads it by address checks nothing); the
    ValueError names ``owner`` and ``name``."""
    if array.shape != shape or array.dtype != dtype or not array.flags.c_contiguous:
        raise ValueError(f"{owner}: {name} must be C-contiguous {np.dtype(dtype)} of "
                         f"shape {shape}, got {array.dtype} {array.shape} "
                         f"(contiguous: {array.flags.c_contiguous})")
    return int(array.ctypes.data)


class PeriodCallback:
    """The physics steps of a control period as one mj_step call (module docstring).

    Args:
        model, data: the plant.
        substeps: physics steps per control period.
        law: the compiled flight law's arrays on ``data.qpos`` and
            ``data.qvel``, writing into a view of ``data.ctrl``
            (``CompiledFlightKernel.law_arguments``).
        hardpoint_sites: site ids of the P hardpoints (a slice or index array).
        obstacle_geoms, moving_geoms: disjoint geom ids whose contacts count.
        ctrl_log: (rows, nu) array that receives ``data.ctrl`` at every step, or None.

    Raises:
        ValueError: for an array or index that does not fit the plant.
        RuntimeError: as :func:`compiled_callback`.

    Attributes (read from the context): ``saturated``, ``contact_events`` and
    ``steps``, as :class:`mjsim.control_period.ControlPeriod`'s.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, substeps: int,
                 law: FlightLawArguments, hardpoint_sites: slice | np.ndarray,
                 obstacle_geoms: set[int], moving_geoms: set[int],
                 ctrl_log: np.ndarray | None = None) -> None:
        self._callback = compiled_callback()
        layout = mjdata_layout()
        layout.check(data)
        self.model, self.data, self.substeps = model, data, substeps
        n = law.index.shape[1]
        sites = np.ascontiguousarray(np.arange(model.nsite)[hardpoint_sites], dtype=np.int64)
        contacts = ContactSlots(model.ngeom, obstacle_geoms, moving_geoms)
        self.period_xy = np.zeros((substeps, sites.size, 2))
        """The running period's per-step xy (substeps, P, 2) [m], written by the callback."""
        # Referenced here so that every address in the context stays valid.
        self._arrays = (law, sites, contacts, ctrl_log)
        ctx = np.zeros(CONTEXT_SIZE, dtype=np.int64)
        if law.qpos.ctypes.data != data.qpos.ctypes.data or law.qpos.size != model.nq:
            raise ValueError("PeriodCallback: the law must read data.qpos")
        if law.qvel.ctypes.data != data.qvel.ctypes.data or law.qvel.size != model.nv:
            raise ValueError("PeriodCallback: the law must read data.qvel")
        ctx[X_DATA] = data._address
        ctx[X_QPOS], ctx[X_NQ] = data.qpos.ctypes.data, model.nq
        ctx[X_QVEL], ctx[X_NV] = data.qvel.ctypes.data, model.nv
        ctx[X_INDEX] = c_array_address(law.index, "index", (13, n), np.int64)
        ctx[X_N] = n
        ctx[X_REFERENCE] = c_array_address(law.reference, "reference", (n, REFERENCE_COLUMNS),
                                    np.float64)
        ctx[X_CONSTANTS] = c_array_address(law.constants, "constants", (CONSTANTS_SIZE,), np.float64)
        ctx[X_THRUSTS] = c_array_address(law.thrusts, "thrusts", (n, 4), np.float64)
        ctrl_start = data.ctrl.ctypes.data
        if not ctrl_start <= ctx[X_THRUSTS] <= ctrl_start + 8 * (model.nu - 4 * n):
            raise ValueError("PeriodCallback: the thrusts must be a view of data.ctrl")
        ctx[X_CTRL], ctx[X_NU] = ctrl_start, model.nu
        if ctrl_log is not None:
            ctx[X_CTRL_LOG] = c_array_address(ctrl_log, "ctrl_log", (len(ctrl_log), model.nu),
                                       np.float64)
            ctx[X_LOG_ROWS] = len(ctrl_log)
        ctx[X_SITE_XPOS] = c_array_address(data.site_xpos, "site_xpos", (model.nsite, 3), np.float64)
        if sites.size == 0:
            raise ValueError("PeriodCallback: no hardpoint sites")
        ctx[X_SITES], ctx[X_POINTS] = sites.ctypes.data, sites.size
        ctx[X_PERIOD_XY], ctx[X_SUBSTEPS] = self.period_xy.ctypes.data, substeps
        ctx[X_NCON] = data._address + layout.ncon_offset
        ctx[X_CONTACT] = data._address + layout.contact_offset
        ctx[X_CONTACT_SIZE], ctx[X_CONTACT_GEOM] = (layout.contact_size,
                                                    layout.contact_geom_offset)
        contacts.fill(ctx)
        self._context = ctx
        self._context_address = int(ctx.ctypes.data)
        self._data_address = int(data._address)
        self._period_xy_address = int(self.period_xy.ctypes.data)

    @property
    def context(self) -> np.ndarray:
        """The run's context (``X_*`` entries), for :mod:`mjsim.fused_sample`,
        which starts periods from compiled code (it points ``X_PERIOD_XY`` at
        the log's row; :meth:`run` points it back at :attr:`period_xy`)."""
        return self._context

    @property
    def callback(self) -> ctypes._CFuncPtr:
        """The control callback this period needs installed."""
        return self._callback

    @property
    def saturated(self) -> int:
        return int(self._context[X_SATURATED])

    @property
    def contact_events(self) -> int:
        return int(self._context[X_CONTACT_EVENTS])

    @property
    def steps(self) -> int:
        return int(self._context[X_STEPS])

    def run(self) -> None:
        """Take the period's steps (the first finishes the caller's mj_step1),
        writing :attr:`period_xy`; inside :func:`installed`.

        Raises:
            RuntimeError: if another period is running in this process.
        """
        if _ACTIVE[0]:
            raise RuntimeError("PeriodCallback: another control period is running")
        if mujoco.get_mjcb_control() is not self._callback:
            raise RuntimeError("PeriodCallback: the control callback is not installed "
                               "(mjsim.step_callback.installed)")
        model, data, ctx = self.model, self.data, self._context
        ctx[X_STEP_IN_PERIOD] = 0
        ctx[X_PERIOD_XY] = self._period_xy_address
        _ACTIVE[0] = self._context_address
        try:
            control_step(self._context_address, self._data_address)  # mj_step2 calls no callback
            mujoco.mj_step2(model, data)
            if self.substeps > 1:
                mujoco.mj_step(model, data, nstep=self.substeps - 1)
        finally:
            _ACTIVE[0] = 0
