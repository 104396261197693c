"""rcl called directly from numba nopython code: the foundation of the compiled servo loop (issue 30).

The per-tick servo loop runs compiled (``@njit(nogil=True)``) in a thread of its own and calls rcl itself:
a wait set, a serialized take, a serialized publish, with no C compiler at install or run time.  It works
on the subscriptions and publishers that rclpy made for the node (``Subscription.handle.pointer`` is the
address of the ``rcl_subscription_t``, ``Publisher.handle.pointer`` of the ``rcl_publisher_t``,
``Context.handle.pointer`` of the ``rcl_context_t``), so the node's name, its topics, types, QoS and its
place in the graph stay exactly what rclpy made.

Libraries.  ``librcl``, ``librcutils``, ``librmw`` and ``librmw_fastrtps_cpp`` are the files of the ROS
wheels that rclpy's own extension has loaded (found in ``/proc/self/maps`` after importing it): the same
library instances, the same globals (rcl's error state, rmw's participant).  Each C function is declared twice:

* as a ctypes prototype in :data:`lib` (pointers as ``c_size_t``), for the Python side (building wait sets
  and buffers, :func:`check`).  Numba calls such ctypes objects from nopython code too, also with
  ``nogil=True`` (it types ``c_size_t`` as ``uintp`` and ``c_void_p`` as ``voidptr``, and passes an int64 or
  uint64 value to either), but it bakes their addresses into the machine code and so refuses
  ``cache=True`` for every function that calls them ("uses dynamic globals");
* as a numba ``ExternalFunction`` of the same symbol (pointers as ``uintp``), which is what the compiled
  helpers below call.  The symbol is resolved by name when the code is compiled or loaded from numba's
  on-disk cache: ``llvmlite.binding.load_library_permanently`` on the very file rclpy loaded makes the
  symbols visible to numba's JIT (dlopen of an already loaded file returns that library), so the helpers
  are cacheable.  :func:`check` verifies that the JIT resolves each symbol to the address ctypes sees.

Memory.  The structs rcl fills in are numpy arrays this module owns (``uint64`` words: their addresses are
stable and Python can read them): the ``rcl_wait_set_t``, each ``rcutils_uint8_array_t`` (a serialized
message) and each ``rmw_message_info_t``.  A serialized message's *data* is rcutils' (its default
allocator; rmw's take grows it with the allocator's ``reallocate`` when a message is larger than its
capacity, moving it): compiled code therefore never keeps a view of the data across a take; it reads the
buffer pointer and the length from the struct each time (:func:`message_bytes`), turning the integer
address into an array with ``numba.carray`` on a pointer made by a one-instruction intrinsic (inttoptr).
Loads through such a pointer are not hoisted across the external calls (LLVM treats memory reached from
an integer address as visible to any opaque call).

Layouts assumed (LP64 Linux; checked on x86_64), pinned with the library versions in
:data:`PINNED_VERSIONS` and :data:`PINNED_PACKAGE_XML`:

* ``rcl_wait_set_t`` (rcl/wait.h), 13 words, 104 bytes: ``subscriptions`` (``const rcl_subscription_t **``)
  at 0, ``size_of_subscriptions`` at 8, ``guard_conditions`` 16 / 24, ``timers`` 32 / 40, ``clients``
  48 / 56, ``services`` 64 / 72, ``events`` 80 / 88, ``impl`` at 96.  After :c:func:`rcl_wait` an entry of
  ``subscriptions`` (``guard_conditions``) is non-NULL if and only if that entity is ready;
* ``rcutils_uint8_array_t`` (= ``rcl_serialized_message_t``; rcutils/types/uint8_array.h), 8 words,
  64 bytes: ``uint8_t *buffer`` at 0, ``size_t buffer_length`` at 8, ``size_t buffer_capacity`` at 16,
  ``rcutils_allocator_t allocator`` (5 pointers: allocate, deallocate, reallocate, zero_allocate, state) at
  24;
* ``rmw_message_info_t`` (rmw/types.h), 64 bytes: ``source_timestamp`` (int64 ns) at 0,
  ``received_timestamp`` at 8, ``publication_sequence_number`` (uint64) at 16,
  ``reception_sequence_number`` at 24, ``publisher_gid`` (``const char *implementation_identifier`` at
  32, ``uint8_t data[16]`` at 40), ``bool from_intra_process`` at 56 (each buffer here has twice that room);
* return codes (rcl/types.h, rmw/ret_types.h): :data:`RCL_RET_OK` 0, :data:`RCL_RET_ERROR` 1,
  :data:`RCL_RET_TIMEOUT` 2, :data:`RCL_RET_SUBSCRIPTION_TAKE_FAILED` 401, :data:`RCL_RET_WAIT_SET_EMPTY`
  901.

:func:`check` verifies the versions, that the loaded files are the wheels' own, and what of the layouts
and codes can be seen at run time; it raises :class:`RclMismatch` with a one-line reason.

The executor.  rclpy's executors (the EventsExecutor as the wait-set ones) serve the subscriptions they
find in ``node.subscriptions`` (the node's ``_subscriptions`` list): the EventsExecutor (C++, in rclpy's
extension) re-reads it when a node is added to it and on each ``wake()`` (which the node's ``create_*``
and ``destroy_*`` call), registers an rmw "new message" callback on each subscription new to it (and takes
its messages when that fires), and clears the callback of each that left the list (both seen in
experiments: test/test_rcl_direct.py).  :func:`create_loop_subscription` makes the subscription with rclpy's
own ``create_subscription`` (graph, type, QoS, QoS-override parameters as rclpy makes them) and takes it
out of that list at once, so that no executor ever takes from it: only the compiled loop does.

Lifetimes.  Compiled code holds bare addresses: a :class:`WaitSet` holds the rclpy handles of its entities
(``with handle:``, rclpy's guard, so a ``destroy`` is deferred until :meth:`WaitSet.close`), and the loop
must have stopped before the wait set is closed and before the context is shut down.  One thread uses one
wait set.
"""
from __future__ import annotations

import base64
import ctypes
import hashlib
import os
import re
from importlib import metadata
from pathlib import Path

import llvmlite.binding as _llvm
import numba
import numpy as np
from numba.core import types as _t
from numba.extending import intrinsic
# importing rclpy's extension loads the libraries of the wheels (the files this module binds to)
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy  # noqa: F401

# ------------------------------------------------------------------------------------------------ pins
# The wheels' versions (distribution metadata) this module was written and checked against; their
# package.xml versions too (the upstream release each wheel was built from).  check() refuses others.
PINNED_VERSIONS = {
    "ros-rcl": "9.2.8",
    "ros-rcutils": "6.7.4",
    "ros-rmw": "7.3.2",
    "ros-rclpy": "7.1.6",
    "ros-rmw-fastrtps-cpp": "8.4.3",
}
PINNED_PACKAGE_XML = {"rcl": "9.2.7", "rcutils": "6.7.4", "rmw": "7.3.2", "rclpy": "7.1.5",
                      "rmw_fastrtps_cpp": "8.4.3"}
PACKAGE_DISTRIBUTIONS = {"rcl": "ros-rcl", "rcutils": "ros-rcutils", "rmw": "ros-rmw", "rclpy": "ros-rclpy",
                         "rmw_fastrtps_cpp": "ros-rmw-fastrtps-cpp"}  # the wheel that installs each package.xml
RMW_IMPLEMENTATION = "rmw_fastrtps_cpp"  # the rmw whose take/publish the layouts were checked with
# the library files bound here, and the wheel (distribution) that installed each
LIBRARIES = {"rcl": ("librcl.so", "ros-rcl"), "rcutils": ("librcutils.so", "ros-rcutils"),
             "rmw": ("librmw.so", "ros-rmw"),
             "rmw_fastrtps_cpp": ("librmw_fastrtps_cpp.so", "ros-rmw-fastrtps-cpp")}
# (librcl of these wheels links librmw_fastrtps_cpp itself: no rmw_implementation indirection)

# return codes (rcl_ret_t = rmw_ret_t = int32_t)
RCL_RET_OK = 0
RCL_RET_ERROR = 1
RCL_RET_TIMEOUT = 2
RCL_RET_INVALID_ARGUMENT = 11
RCL_RET_SUBSCRIPTION_TAKE_FAILED = 401
RCL_RET_WAIT_SET_EMPTY = 901

# struct layouts, in 8-byte words
WAIT_SET_WORDS = 13  # rcl_wait_set_t
WS_SUBSCRIPTIONS, WS_SIZE_OF_SUBSCRIPTIONS = 0, 1
WS_GUARD_CONDITIONS, WS_SIZE_OF_GUARD_CONDITIONS = 2, 3
WS_SIZES = (1, 3, 5, 7, 9, 11)  # size_of_ subscriptions, guard_conditions, timers, clients, services, events
WS_IMPL = 12
UINT8_ARRAY_WORDS = 8  # rcutils_uint8_array_t
MSG_BUFFER, MSG_LENGTH, MSG_CAPACITY, MSG_ALLOCATOR = 0, 1, 2, 3
MESSAGE_INFO_BYTES = 64  # rmw_message_info_t
INFO_SOURCE_TIMESTAMP, INFO_RECEIVED_TIMESTAMP = 0, 1
INFO_PUBLICATION_SEQUENCE, INFO_RECEPTION_SEQUENCE = 2, 3
INFO_GID_IMPLEMENTATION, INFO_GID_DATA_BYTE, INFO_FROM_INTRA_PROCESS_BYTE = 4, 40, 56
SEQUENCE_NUMBER_UNSUPPORTED = 2 ** 64 - 1  # RMW_MESSAGE_INFO_SEQUENCE_NUMBER_UNSUPPORTED (Fast DDS: reception)
_SENTINEL = 0x5A5A5A5A5A5A5A5A  # fills the room after a struct, to see that nothing wrote past its size


class RclMismatch(RuntimeError):
    """The installed ROS libraries are not the ones this module's layouts and codes were pinned against."""


# ------------------------------------------------------------------------------------------- libraries
def loaded_library_paths() -> dict[str, Path]:
    """The files of librcl / librcutils / librmw / librmw_fastrtps_cpp mapped in this process (rclpy's
    extension loaded them)."""
    wanted = {soname: key for key, (soname, _dist) in LIBRARIES.items()}
    found: dict[str, Path] = {}
    with open("/proc/self/maps") as maps:
        for line in maps:
            parts = line.split(maxsplit=5)
            if len(parts) == 6 and os.path.basename(parts[5].strip()) in wanted:
                found[wanted[os.path.basename(parts[5].strip())]] = Path(parts[5].strip()).resolve()
    missing = sorted(set(LIBRARIES) - set(found))
    if missing:
        raise RclMismatch(f"rclpy's extension did not load {', '.join(LIBRARIES[m][0] for m in missing)}: "
                          "not the ROS wheels this module binds to")
    return found


class _Allocator(ctypes.Structure):
    """rcutils_allocator_t (rcutils/allocator.h): four function pointers and a state pointer."""
    _fields_ = [("allocate", ctypes.c_size_t), ("deallocate", ctypes.c_size_t),
                ("reallocate", ctypes.c_size_t), ("zero_allocate", ctypes.c_size_t), ("state", ctypes.c_size_t)]


class _ErrorString(ctypes.Structure):
    """rcutils_error_string_t: ``char str[RCUTILS_ERROR_MESSAGE_MAX_LENGTH]`` (1024)."""
    _fields_ = [("str", ctypes.c_char * 1024)]


_P, _S, _I32, _I64 = ctypes.c_size_t, ctypes.c_size_t, ctypes.c_int32, ctypes.c_int64
# name: (library, restype, argtypes, doc).  Pointers are c_size_t (numba: uintp).
_PROTOTYPES = {
    "rcl_wait_set_init": ("rcl", _I32, [_P, _S, _S, _S, _S, _S, _S, _P, _Allocator],
                          "Allocate the wait set's entity arrays (sizes: subscriptions, guard conditions, timers, "
                          "clients, services, events) and its rmw wait set, on a context; the allocator by value."),
    "rcl_wait_set_fini": ("rcl", _I32, [_P], "Free what rcl_wait_set_init allocated; the struct reads all zero."),
    "rcl_wait_set_clear": ("rcl", _I32, [_P], "Set every entry of the entity arrays to NULL (sizes unchanged)."),
    "rcl_wait_set_add_subscription": ("rcl", _I32, [_P, _P, _P],
                                      "Put a subscription in the next free slot (index written to the 3rd "
                                      "argument unless NULL)."),
    "rcl_wait_set_add_guard_condition": ("rcl", _I32, [_P, _P, _P], "Same, a guard condition."),
    "rcl_wait_set_is_valid": ("rcl", ctypes.c_bool, [_P], "Whether the wait set was initialised and not finalised."),
    "rcl_wait": ("rcl", _I32, [_P, _I64],
                 "Block until an entity is ready or timeout ns pass (<0: forever, 0: poll); the entries of the "
                 "entities that are not ready are set to NULL.  RCL_RET_OK, RCL_RET_TIMEOUT, "
                 "RCL_RET_WAIT_SET_EMPTY or an error."),
    "rcl_take_serialized_message": ("rcl", _I32, [_P, _P, _P, _P],
                                    "Take the oldest message of a subscription as CDR bytes into a "
                                    "serialized message (grown with its allocator if too small) and its "
                                    "rmw_message_info_t (may be NULL); allocation NULL.  RCL_RET_OK or "
                                    "RCL_RET_SUBSCRIPTION_TAKE_FAILED (nothing to take), or an error."),
    "rcl_publish_serialized_message": ("rcl", _I32, [_P, _P, _P],
                                       "Publish the bytes of a serialized message (length bytes from buffer); "
                                       "allocation NULL."),
    "rcutils_get_default_allocator": ("rcutils", _Allocator, [], "The malloc-based allocator, by value."),
    "rcutils_uint8_array_init": ("rcutils", _I32, [_P, _S, _P],
                                 "Allocate capacity bytes with the allocator (by pointer, copied into the "
                                 "struct); length 0."),
    "rcutils_uint8_array_fini": ("rcutils", _I32, [_P], "Free the buffer; buffer NULL, length and capacity 0."),
    "rcutils_uint8_array_resize": ("rcutils", _I32, [_P, _S],
                                   "Reallocate to new_size bytes (capacity = new_size; length cut to it)."),
    "rcutils_reset_error": ("rcutils", None, [], "Clear this thread's error state (rcl_reset_error)."),
    "rcutils_error_is_set": ("rcutils", ctypes.c_bool, [], "Whether this thread's error state is set."),
    "rcutils_get_error_string": ("rcutils", _ErrorString, [], "This thread's error message, by value."),
    "rmw_get_implementation_identifier": ("rmw_fastrtps_cpp", ctypes.c_char_p, [], "The rmw implementation's name."),
}


class _Lib:
    """The ctypes prototypes (an attribute per C function, its ``__doc__`` what it does) and the libraries'
    paths (``paths``)."""

    def __init__(self):
        self.paths = loaded_library_paths()
        self.cdll = {key: ctypes.CDLL(str(path)) for key, path in self.paths.items()}
        for name, (key, restype, argtypes, doc) in _PROTOTYPES.items():
            fn = getattr(self.cdll[key], name)
            fn.restype, fn.argtypes = restype, argtypes
            fn.__doc__ = f"{name}: {doc}"
            setattr(self, name, fn)
        for key in ("rcl", "rcutils"):  # (the symbols the compiled helpers call, for the JIT: see the module doc)
            _llvm.load_library_permanently(str(self.paths[key]))

    def address(self, name: str) -> int:
        return ctypes.cast(getattr(self, name), ctypes.c_void_p).value

    def error(self) -> str:
        """rcl's error message of this thread (and reset it)."""
        msg = self.rcutils_get_error_string().str.decode(errors="replace")
        self.rcutils_reset_error()
        return msg


lib = _Lib()

# ---------------------------------------------------------------------------- the compiled side's calls
_u = _t.uintp
_ext_wait_set_clear = _t.ExternalFunction("rcl_wait_set_clear", _t.int32(_u))
_ext_add_subscription = _t.ExternalFunction("rcl_wait_set_add_subscription", _t.int32(_u, _u, _u))
_ext_add_guard_condition = _t.ExternalFunction("rcl_wait_set_add_guard_condition", _t.int32(_u, _u, _u))
_ext_wait = _t.ExternalFunction("rcl_wait", _t.int32(_u, _t.int64))
_ext_take = _t.ExternalFunction("rcl_take_serialized_message", _t.int32(_u, _u, _u, _u))
_ext_publish = _t.ExternalFunction("rcl_publish_serialized_message", _t.int32(_u, _u, _u))
_ext_resize = _t.ExternalFunction("rcutils_uint8_array_resize", _t.int32(_u, _u))
_ext_reset_error = _t.ExternalFunction("rcutils_reset_error", _t.void())
# (a C bool result is declared uint8: numba mis-lowers an ExternalFunction returning boolean)
_ext_error_is_set = _t.ExternalFunction("rcutils_error_is_set", _t.uint8())
EXTERNAL_SYMBOLS = ("rcl_wait_set_clear", "rcl_wait_set_add_subscription", "rcl_wait_set_add_guard_condition",
                    "rcl_wait", "rcl_take_serialized_message", "rcl_publish_serialized_message",
                    "rcutils_uint8_array_resize", "rcutils_reset_error", "rcutils_error_is_set")


def _as_pointer(element, address):
    """Typing and codegen of an intrinsic that turns an integer address into an ``element*``: one inttoptr."""
    if not isinstance(address, _t.Integer):
        return None
    sig = _t.CPointer(element)(address)

    def codegen(context, builder, signature, args):
        value = context.cast(builder, args[0], signature.args[0], _t.uintp)
        return builder.inttoptr(value, context.get_value_type(signature.return_type))

    return sig, codegen


@intrinsic
def u8_pointer(typingctx, address):
    """An integer address as a ``uint8*`` (nopython only): ``numba.carray(u8_pointer(a), n)`` is a view."""
    return _as_pointer(_t.uint8, address)


@intrinsic
def u64_pointer(typingctx, address):
    """An integer address as a ``uint64*`` (nopython only)."""
    return _as_pointer(_t.uint64, address)


@numba.njit(nogil=True, cache=True)
def wait(ws, subs, timeout_ns):
    """Wait on the subscriptions ``subs`` (uint64 array of ``rcl_subscription_t`` addresses) with the wait
    set at address ``ws`` (made for at least ``subs.size`` subscriptions): rcl_wait_set_clear, one
    rcl_wait_set_add_subscription each, rcl_wait with ``timeout_ns``.  The return code of the first call
    that failed, else rcl_wait's (RCL_RET_OK: see :func:`subscription_ready`; RCL_RET_TIMEOUT)."""
    return wait_guarded(ws, subs, np.zeros(0, dtype=np.uint64), timeout_ns)


@numba.njit(nogil=True, cache=True)
def wait_guarded(ws, subs, guards, timeout_ns):
    """:func:`wait`, with the guard conditions ``guards`` (uint64 array of ``rcl_guard_condition_t``
    addresses) in the wait set too: another thread's ``GuardCondition.trigger()`` ends the wait."""
    ret = _ext_wait_set_clear(ws)
    if ret != 0:
        return ret
    for i in range(subs.size):
        ret = _ext_add_subscription(ws, subs[i], 0)
        if ret != 0:
            return ret
    for i in range(guards.size):
        ret = _ext_add_guard_condition(ws, guards[i], 0)
        if ret != 0:
            return ret
    return _ext_wait(ws, timeout_ns)


@numba.njit(nogil=True, cache=True)
def subscription_ready(ws, i):
    """After :func:`wait` returned RCL_RET_OK: is subscription ``i`` (its slot) ready?"""
    entries = numba.carray(u64_pointer(numba.carray(u64_pointer(ws), WAIT_SET_WORDS)[WS_SUBSCRIPTIONS]), i + 1)
    return entries[i] != 0


@numba.njit(nogil=True, cache=True)
def guard_condition_ready(ws, i):
    """After :func:`wait_guarded` returned RCL_RET_OK: was guard condition ``i`` triggered?"""
    words = numba.carray(u64_pointer(ws), WAIT_SET_WORDS)
    entries = numba.carray(u64_pointer(words[WS_GUARD_CONDITIONS]), i + 1)
    return entries[i] != 0


@numba.njit(nogil=True, cache=True)
def take(sub, msg, info):
    """rcl_take_serialized_message(sub, msg, info, NULL): RCL_RET_OK (the CDR bytes are in the serialized
    message at ``msg``, :func:`message_bytes`), RCL_RET_SUBSCRIPTION_TAKE_FAILED (none), or an error."""
    return _ext_take(sub, msg, info, 0)


@numba.njit(nogil=True, cache=True)
def publish(pub, msg):
    """rcl_publish_serialized_message(pub, msg, NULL): the ``length`` bytes of the serialized message at
    ``msg``.  On an error rcl's error state is set: :func:`reset_error` before calling again."""
    return _ext_publish(pub, msg, 0)


@numba.njit(nogil=True, cache=True)
def reset_error():
    """rcutils_reset_error: clear this thread's rcl error state (after a failed call)."""
    _ext_reset_error()


@numba.njit(nogil=True, cache=True)
def error_is_set():
    """rcutils_error_is_set: whether a failed call left this thread's rcl error state set."""
    return _ext_error_is_set() != 0


@numba.njit(nogil=True, cache=True)
def message_fields(msg):
    """The first three words of the ``rcutils_uint8_array_t`` at ``msg``: buffer address, length,
    capacity (a view: writing ``[MSG_LENGTH]`` sets the length)."""
    return numba.carray(u64_pointer(msg), 3)


@numba.njit(nogil=True, cache=True)
def message_bytes(msg):
    """The message's bytes (``length`` of them) as a uint8 view of its buffer, read from the struct now:
    valid until the next take into ``msg`` (which may move the buffer)."""
    fields = numba.carray(u64_pointer(msg), 3)
    return numba.carray(u8_pointer(fields[MSG_BUFFER]), np.intp(fields[MSG_LENGTH]))


@numba.njit(nogil=True, cache=True)
def message_buffer(msg):
    """The whole buffer (``capacity`` bytes) as a uint8 view, for writing a message to publish."""
    fields = numba.carray(u64_pointer(msg), 3)
    return numba.carray(u8_pointer(fields[MSG_BUFFER]), np.intp(fields[MSG_CAPACITY]))


@numba.njit(nogil=True, cache=True)
def set_message_length(msg, n):
    """Set the length to ``n`` bytes: False (nothing set) if ``n`` exceeds the capacity (:func:`reserve`)."""
    fields = numba.carray(u64_pointer(msg), 3)
    if n < 0 or np.uint64(n) > fields[MSG_CAPACITY]:
        return False
    fields[MSG_LENGTH] = n
    return True


@numba.njit(nogil=True, cache=True)
def reserve(msg, n):
    """Grow the buffer to at least ``n`` bytes (rcutils_uint8_array_resize; moves it): a return code."""
    if numba.carray(u64_pointer(msg), 3)[MSG_CAPACITY] >= np.uint64(n):
        return 0
    return _ext_resize(msg, n)


# --------------------------------------------------------------------------------- the Python side
def _words(n: int, sentinel_words: int = 0) -> np.ndarray:
    """Zeroed uint64 storage for a struct of ``n`` words, followed by ``sentinel_words`` of _SENTINEL."""
    a = np.zeros(n + sentinel_words, dtype=np.uint64)
    a[n:] = _SENTINEL
    return a


def _view(address: int, n: int) -> np.ndarray:
    """A numpy uint64 view of ``n`` words at ``address`` (memory someone else owns)."""
    if n == 0 or address == 0:
        return np.zeros(0, dtype=np.uint64)
    return np.ctypeslib.as_array((ctypes.c_uint64 * n).from_address(address))


def _call(what: str, ret: int) -> None:
    if ret != RCL_RET_OK:
        raise RuntimeError(f"{what} failed ({ret}): {lib.error()}")


_DEFAULT_ALLOCATOR = lib.rcutils_get_default_allocator()


class SerializedMessage:
    """An ``rcutils_uint8_array_t`` (a ``rcl_serialized_message_t``) in memory of ours, its data allocated
    by rcutils' default allocator (``capacity`` bytes to start with; take grows it as needed).

    ``address``: the struct's, for :func:`take` / :func:`publish` / :func:`message_bytes`;
    ``fields``: a live view of (buffer address, length, capacity)."""

    def __init__(self, capacity: int = 4096, data: bytes | None = None):
        self._struct = _words(UINT8_ARRAY_WORDS)
        self.address = int(self._struct.ctypes.data)
        _call("rcutils_uint8_array_init", lib.rcutils_uint8_array_init(self.address, max(capacity, len(data or b"")),
                                                                       ctypes.addressof(_DEFAULT_ALLOCATOR)))
        self.fields = self._struct[:3]
        if data is not None:
            self.set(data)

    def set(self, data: bytes) -> None:
        """Copy ``data`` in (growing the buffer if needed) and set the length."""
        if len(data) > int(self.fields[MSG_CAPACITY]):
            _call("rcutils_uint8_array_resize", lib.rcutils_uint8_array_resize(self.address, len(data)))
        ctypes.memmove(int(self.fields[MSG_BUFFER]), data, len(data))
        self.fields[MSG_LENGTH] = len(data)

    def tobytes(self) -> bytes:
        return ctypes.string_at(int(self.fields[MSG_BUFFER]), int(self.fields[MSG_LENGTH]))

    def close(self) -> None:
        if self._struct is not None and self.fields[MSG_BUFFER]:
            lib.rcutils_uint8_array_fini(self.address)
        self._struct = self.fields = None

    def __del__(self):
        if getattr(self, "_struct", None) is not None:
            self.close()


class MessageInfo:
    """Room for an ``rmw_message_info_t`` (twice its assumed size): ``address`` and ``words`` (uint64 view:
    ``[INFO_PUBLICATION_SEQUENCE]``, ``[INFO_RECEPTION_SEQUENCE]``, ``[INFO_SOURCE_TIMESTAMP]``, ...)."""

    def __init__(self):
        self.words = _words(MESSAGE_INFO_BYTES // 8, MESSAGE_INFO_BYTES // 8)
        self.address = int(self.words.ctypes.data)

    def implementation(self) -> str:
        """``publisher_gid.implementation_identifier`` of the last message taken."""
        ptr = int(self.words[INFO_GID_IMPLEMENTATION])
        return ctypes.string_at(ptr).decode() if ptr else ""


class WaitSet:
    """An ``rcl_wait_set_t`` for the rclpy ``subscriptions`` (and ``guard_conditions``, e.g. an
    ``rclpy.guard_condition.GuardCondition`` made on the context, to wake the loop), on ``context`` (rclpy's;
    default: the default context).

    For the compiled loop, plain integers and numpy arrays:

    * ``address``: the wait set's (:func:`wait` / :func:`wait_guarded`);
    * ``subscriptions`` / ``guard_conditions``: uint64 arrays of the entities' rcl addresses, in order;
    * ``ready_subscriptions`` / ``ready_guard_conditions``: live uint64 views of rcl's own entity arrays
      (non-zero after a wait: ready), for Python; compiled code uses :func:`subscription_ready`.

    It holds the entities' rclpy handles (and the context's) until :meth:`close`, so that rclpy defers
    their destruction while compiled code may use them.  Close it only after the loop stopped."""

    def __init__(self, subscriptions=(), guard_conditions=(), context=None):
        import rclpy

        self.context = context or rclpy.get_default_context()
        self._entities = [*subscriptions, *guard_conditions]
        self._held = []
        try:
            for handle in (self.context.handle, *(e.handle for e in self._entities)):
                handle.__enter__()
                self._held.append(handle)
            self.subscriptions = np.array([s.handle.pointer for s in subscriptions], dtype=np.uint64)
            self.guard_conditions = np.array([g.handle.pointer for g in guard_conditions], dtype=np.uint64)
            self._struct = _words(WAIT_SET_WORDS)
            self.address = int(self._struct.ctypes.data)
            _call("rcl_wait_set_init", lib.rcl_wait_set_init(
                self.address, len(self.subscriptions), len(self.guard_conditions), 0, 0, 0, 0,
                self.context.handle.pointer, _DEFAULT_ALLOCATOR))
        except BaseException:
            self._release()
            raise
        words = self._struct
        if (words[WS_SIZE_OF_SUBSCRIPTIONS], words[WS_SIZE_OF_GUARD_CONDITIONS]) != \
                (len(self.subscriptions), len(self.guard_conditions)):
            self.close()
            raise RclMismatch(f"rcl_wait_set_t: the sizes do not read {len(self.subscriptions)}, "
                              f"{len(self.guard_conditions)} at words {WS_SIZE_OF_SUBSCRIPTIONS}, "
                              f"{WS_SIZE_OF_GUARD_CONDITIONS}: not the layout assumed")
        self.ready_subscriptions = _view(int(words[WS_SUBSCRIPTIONS]), len(self.subscriptions))
        self.ready_guard_conditions = _view(int(words[WS_GUARD_CONDITIONS]), len(self.guard_conditions))

    def _release(self):
        for handle in reversed(self._held):
            handle.__exit__(None, None, None)
        self._held = []

    def close(self) -> None:
        """rcl_wait_set_fini and release the handles (the views are dropped: rcl freed their memory)."""
        if getattr(self, "_struct", None) is not None:
            lib.rcl_wait_set_fini(self.address)
            self._struct = None
            self.ready_subscriptions = self.ready_guard_conditions = np.zeros(0, dtype=np.uint64)
        self._release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _executor_took(_msg) -> None:
    raise RuntimeError("an executor took a message from a compiled loop's subscription")


def create_loop_subscription(node, msg_type, topic: str, qos_profile, callback=None):
    """A subscription of ``node`` (raw: CDR bytes) that only the compiled loop takes from.

    Made by rclpy's ``node.create_subscription`` (so the graph shows it on the node with its type and QoS,
    its QoS-override parameters and event handlers are rclpy's), in a callback group of its own, then taken
    out of ``node.subscriptions``, the list rclpy's executors read: no executor registers it, waits on it
    or takes from it (see the module doc).  ``callback`` is never called by design (default: one that
    raises).  Call this from the thread that spins the node's executor (or before it spins): the executor
    re-reads the list only inside its own calls.  Destroy it with :func:`destroy_loop_subscription`
    (``node.destroy_node`` no longer knows it)."""
    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup

    sub = node.create_subscription(msg_type, topic, callback or _executor_took, qos_profile,
                                   callback_group=MutuallyExclusiveCallbackGroup(), raw=True)
    node._subscriptions.remove(sub)
    node._wake_executor()  # (an executor that saw it meanwhile drops it at its next update)
    return sub


def destroy_loop_subscription(node, sub) -> None:
    """Destroy a subscription of :func:`create_loop_subscription` (and its event handlers on the node)."""
    for handler in sub.event_handlers:
        if handler in node.waitables:
            node.remove_waitable(handler)
    sub.destroy()  # (rclpy's: its event handlers' and its own handle, when no longer in use)


# ------------------------------------------------------------------------------------------------ check
def _dist_file(dist: metadata.Distribution, path: Path):
    """The RECORD entry of ``dist`` that is ``path`` (or None)."""
    for f in dist.files or ():
        if Path(f.locate()).resolve() == path:
            return f
    return None


def _check_versions(expected_versions: dict, expected_package_xml: dict) -> None:
    for dist_name, pinned in expected_versions.items():
        try:
            installed = metadata.version(dist_name)
        except metadata.PackageNotFoundError:
            raise RclMismatch(f"{dist_name} is not installed, the compiled servo loop was built against "
                              f"{pinned}") from None
        if installed != pinned:
            raise RclMismatch(f"{dist_name} {installed} is installed, the compiled servo loop was built against "
                              f"{pinned}: its struct layouts and return codes are pinned to that release "
                              "(pdtm_ros/ros/rcl_direct.py PINNED_VERSIONS)")
    for package, pinned in expected_package_xml.items():
        dist_name = PACKAGE_DISTRIBUTIONS.get(package, "ros-" + package.replace("_", "-"))
        xml = next((Path(f.locate()) for f in (metadata.distribution(dist_name).files or ())
                    if f.as_posix().endswith(f"share/{package}/package.xml")), None)
        m = re.search(r"<version>\s*([^<\s]+)\s*</version>", xml.read_text()) if xml and xml.exists() else None
        installed = m.group(1) if m else None
        if installed != pinned:
            raise RclMismatch(f"{package} {installed or '(no package.xml)'} is installed (share/{package}/package.xml "
                              f"of {dist_name}), the compiled servo loop was built against {pinned}")


def _check_libraries() -> None:
    """Each bound file is the one its wheel installed, unchanged (RECORD's sha256), and the JIT resolves the
    symbols the compiled helpers call to the addresses ctypes sees."""
    for key, (soname, dist_name) in LIBRARIES.items():
        path = lib.paths[key]
        entry = _dist_file(metadata.distribution(dist_name), path)
        if entry is None:
            raise RclMismatch(f"{path} (loaded by rclpy) is not a file of {dist_name}'s wheel")
        if entry.hash is not None:
            digest = base64.urlsafe_b64encode(hashlib.sha256(path.read_bytes()).digest()).rstrip(b"=").decode()
            if digest != entry.hash.value:
                raise RclMismatch(f"{path} is not the file {dist_name} {metadata.version(dist_name)} installed "
                                  "(its sha256 differs from the wheel's RECORD)")
    for name in EXTERNAL_SYMBOLS:
        jit, ct = _llvm.address_of_symbol(name), lib.address(name)
        if jit != ct:
            raise RclMismatch(f"numba's JIT resolves {name} to {jit and hex(jit)}, rclpy's library has it at "
                              f"{hex(ct)}: two copies of the library")
    identifier = lib.rmw_get_implementation_identifier().decode()
    if identifier != RMW_IMPLEMENTATION:
        raise RclMismatch(f"the rmw implementation is {identifier}, the compiled servo loop was checked with "
                          f"{RMW_IMPLEMENTATION}")


def _check_uint8_array() -> None:
    capacity = 4096
    s = _words(UINT8_ARRAY_WORDS, UINT8_ARRAY_WORDS)
    a = int(s.ctypes.data)
    _call("rcutils_uint8_array_init", lib.rcutils_uint8_array_init(a, capacity, ctypes.addressof(_DEFAULT_ALLOCATOR)))
    try:
        alloc = [getattr(_DEFAULT_ALLOCATOR, f) for f, _ in _Allocator._fields_]
        got = (s[MSG_BUFFER] != 0, int(s[MSG_LENGTH]), int(s[MSG_CAPACITY]), [int(w) for w in s[MSG_ALLOCATOR:8]])
        if got != (True, 0, capacity, alloc):
            raise RclMismatch(f"rcutils_uint8_array_t after init with capacity {capacity}: words 0-7 read "
                              f"{[hex(int(w)) for w in s[:8]]}, not (buffer, 0, {capacity}, the default allocator)")
        _call("rcutils_uint8_array_resize", lib.rcutils_uint8_array_resize(a, 2 * capacity))
        if int(s[MSG_CAPACITY]) != 2 * capacity or not s[MSG_BUFFER]:
            raise RclMismatch(f"rcutils_uint8_array_t after a resize to {2 * capacity}: the capacity (word "
                              f"{MSG_CAPACITY}) reads {int(s[MSG_CAPACITY])}")
    finally:
        lib.rcutils_uint8_array_fini(a)
    if s[:3].any() or (s[UINT8_ARRAY_WORDS:] != _SENTINEL).any():
        raise RclMismatch("rcutils_uint8_array_t after fini: buffer, length, capacity not zero or bytes past the "
                          f"assumed {8 * UINT8_ARRAY_WORDS}-byte struct written")


def _check_wait_set(context) -> None:
    from rclpy.guard_condition import GuardCondition

    sizes = (3, 2, 1, 4, 5, 6)
    s = _words(WAIT_SET_WORDS, 3)
    a = int(s.ctypes.data)
    with context.handle:
        _call("rcl_wait_set_init", lib.rcl_wait_set_init(a, *sizes, context.handle.pointer, _DEFAULT_ALLOCATOR))
        try:
            read = tuple(int(s[w]) for w in WS_SIZES)
            arrays = [int(s[w - 1]) for w in WS_SIZES]
            if read != sizes or not all(arrays) or not s[WS_IMPL] or (s[WAIT_SET_WORDS:] != _SENTINEL).any():
                raise RclMismatch(f"rcl_wait_set_t after init with sizes {sizes}: words {WS_SIZES} read {read} "
                                  f"(arrays {[hex(p) for p in arrays]}, impl {hex(int(s[WS_IMPL]))}): not the "
                                  f"{8 * WAIT_SET_WORDS}-byte layout assumed")
            if not lib.rcl_wait_set_is_valid(a):
                raise RclMismatch("rcl_wait_set_is_valid is false after rcl_wait_set_init")
        finally:
            lib.rcl_wait_set_fini(a)
        if s[:WAIT_SET_WORDS].any():
            raise RclMismatch("rcl_wait_set_t after rcl_wait_set_fini does not read all zero")
        # the return codes of a wait, and the guard conditions' array
        gc = GuardCondition(None, None, context=context)
        try:
            with WaitSet(guard_conditions=[gc], context=context) as ws:
                empty = np.zeros(0, dtype=np.uint64)
                timeout = wait_guarded(ws.address, empty, ws.guard_conditions, 0)
                gc.trigger()
                ok = wait_guarded(ws.address, empty, ws.guard_conditions, 1_000_000_000)
                ready = guard_condition_ready(ws.address, 0)
            with WaitSet(context=context) as ws:
                nothing = wait(ws.address, empty, 0)
                reset_error()
        finally:
            gc.destroy()
        if (timeout, ok, bool(ready), nothing) != (RCL_RET_TIMEOUT, RCL_RET_OK, True, RCL_RET_WAIT_SET_EMPTY):
            raise RclMismatch(f"rcl_wait returned {timeout} (untriggered, no timeout), {ok} and ready={bool(ready)} "
                              f"(triggered), {nothing} (empty wait set): not RCL_RET_TIMEOUT={RCL_RET_TIMEOUT}, "
                              f"RCL_RET_OK={RCL_RET_OK} and True, RCL_RET_WAIT_SET_EMPTY={RCL_RET_WAIT_SET_EMPTY}")


def _check_loopback(node, timeout: float = 5.0) -> None:
    """A message through a publisher and a loop subscription of ``node`` on a hidden topic: take on an empty
    subscription, the ready entry after a wait, the bytes and length taken, the message info's layout.

    rcl zero-initialises the message info at every take, also one that finds nothing: on a buffer filled
    with the sentinel, that writes exactly the struct's bytes, which shows its size."""
    import time

    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import UInt64

    topic = f"/_rcl_direct_check_{os.getpid()}"
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(UInt64, topic, qos)
    sub = create_loop_subscription(node, UInt64, topic, qos)
    data = b"\x00\x01\x00\x00" + (0x1122334455667788).to_bytes(8, "little")
    # a 4-byte buffer: the take must grow it (rmw resizes with the struct's allocator, moving the buffer)
    out, got, info = SerializedMessage(data=data), SerializedMessage(capacity=4), MessageInfo()
    info.words[:] = _SENTINEL
    try:
        with WaitSet([sub], context=node.context) as ws:
            empty = take(ws.subscriptions[0], got.address, info.address)
            zeroed = info.words.copy()
            t0 = time.monotonic()
            while pub.get_subscription_count() < 1 and time.monotonic() - t0 < timeout:
                time.sleep(0.005)
            if pub.get_subscription_count() < 1:
                raise RuntimeError(f"rcl_direct.check(node=...): the node's own publisher and subscription on {topic} "
                                   f"did not match within {timeout} s (a participant that ignores its own endpoints, "
                                   "fastdds.ignore_local_endpoints?): no loopback possible, check without node=")
            _call("rcl_publish_serialized_message", publish(pub.handle.pointer, out.address))
            ret = wait(ws.address, ws.subscriptions, int(timeout * 1e9))
            ready = bool(subscription_ready(ws.address, 0)), bool(ws.ready_subscriptions[0])
            info.words[:] = _SENTINEL
            taken = take(ws.subscriptions[0], got.address, info.address)
            received, capacity = got.tobytes(), int(got.fields[MSG_CAPACITY])
            fields = info.words.copy()
            implementation = info.implementation()
    finally:
        destroy_loop_subscription(node, sub)
        node.destroy_publisher(pub)
        out.close()
        got.close()
    n = MESSAGE_INFO_BYTES // 8
    if empty != RCL_RET_SUBSCRIPTION_TAKE_FAILED:
        raise RclMismatch(f"rcl_take_serialized_message on an empty subscription returned {empty}, not "
                          f"RCL_RET_SUBSCRIPTION_TAKE_FAILED={RCL_RET_SUBSCRIPTION_TAKE_FAILED}")
    if zeroed[:n - 1].any() or zeroed[n - 1] & 0xFF or (zeroed[n:] != _SENTINEL).any():
        raise RclMismatch(f"rmw_message_info_t zero-initialised by a take reads {[hex(int(x)) for x in zeroed]}: "
                          f"not a {MESSAGE_INFO_BYTES}-byte struct")
    if ret != RCL_RET_OK or ready != (True, True) or taken != RCL_RET_OK:
        raise RclMismatch(f"loopback: rcl_wait returned {ret}, the subscription's entry read {ready} (compiled, "
                          f"numpy), the take {taken}: not RCL_RET_OK, non-NULL, RCL_RET_OK")
    if received != data or capacity < len(data):
        raise RclMismatch(f"loopback: took {received.hex()} (capacity {capacity}), published {data.hex()}: not the "
                          "serialized message layout assumed")
    intra = int(fields[INFO_FROM_INTRA_PROCESS_BYTE // 8]) & 0xFF
    stamps = int(fields[INFO_SOURCE_TIMESTAMP]), int(fields[INFO_RECEIVED_TIMESTAMP])
    if implementation != RMW_IMPLEMENTATION or int(fields[INFO_PUBLICATION_SEQUENCE]) != 1 or \
            int(fields[INFO_RECEPTION_SEQUENCE]) not in (1, SEQUENCE_NUMBER_UNSUPPORTED) or \
            not all(0 < t < 2 ** 63 for t in stamps) or intra not in (0, 1) or (fields[n:] != _SENTINEL).any():
        raise RclMismatch(f"rmw_message_info_t after a take reads {[hex(int(x)) for x in fields]}: not the "
                          f"{MESSAGE_INFO_BYTES}-byte layout assumed (timestamps, publication sequence number 1, gid "
                          f"implementation '{RMW_IMPLEMENTATION}' at byte {8 * INFO_GID_IMPLEMENTATION}, "
                          "from_intra_process)")


def check(expected_versions: dict | None = None, expected_package_xml: dict | None = None, context=None,
          node=None) -> None:
    """Verify what this module assumes; raise :class:`RclMismatch` (one line: what differs) if not.

    Always: the wheels' versions (``expected_versions``, default :data:`PINNED_VERSIONS`) and package.xml
    versions (default :data:`PINNED_PACKAGE_XML`); that the librcl / librcutils / librmw rclpy loaded are
    those wheels' files, unchanged; that numba's JIT resolves the helpers' symbols to rclpy's libraries;
    the rmw implementation; the ``rcutils_uint8_array_t`` layout (after init with a capacity: buffer set,
    length 0, that capacity, the allocator copied; after a resize the new capacity; after fini zero; nothing
    written past 64 bytes).  With a ``context`` (an initialised rclpy Context): the ``rcl_wait_set_t``
    layout (each of the six sizes given to init read back at its word; arrays and impl set; nothing
    written past 104 bytes; all zero after fini) and the wait's return codes (TIMEOUT, OK with the guard
    condition's entry non-NULL, WAIT_SET_EMPTY), through the compiled helpers.  With a ``node``: a loopback
    on a hidden topic (publisher and loop subscription made and destroyed): TAKE_FAILED when empty, the
    ready entry, the bytes taken, and the ``rmw_message_info_t`` fields (implementation identifier at byte
    32, publication sequence number 1, exactly 64 bytes zeroed by a take that found nothing); a participant
    that ignores its own endpoints (``fastdds.ignore_local_endpoints``) cannot: RuntimeError."""
    _check_versions(PINNED_VERSIONS if expected_versions is None else expected_versions,
                    PINNED_PACKAGE_XML if expected_package_xml is None else expected_package_xml)
    _check_libraries()
    _check_uint8_array()
    if node is not None and context is None:
        context = node.context
    if context is not None:
        _check_wait_set(context)
    if node is not None:
        _check_loopback(node)


__all__ = [
    "RclMismatch", "check", "lib", "WaitSet", "SerializedMessage", "MessageInfo", "create_loop_subscription",
    "destroy_loop_subscription", "wait", "wait_guarded", "subscription_ready", "guard_condition_ready", "take",
    "publish", "reset_error", "error_is_set", "message_fields", "message_bytes", "message_buffer",
    "set_message_length", "reserve", "u8_pointer", "u64_pointer", "PINNED_VERSIONS", "PINNED_PACKAGE_XML",
    "RCL_RET_OK", "RCL_RET_ERROR", "RCL_RET_TIMEOUT", "RCL_RET_SUBSCRIPTION_TAKE_FAILED", "RCL_RET_WAIT_SET_EMPTY",
]
