"""Instruments: displacement transducers and load cells as a DAQ reads them.

Each channel reads ``quantise(clip(true + bias + sigma * noise))`` where the
A/D converter has ``bits`` over ``[-range, +range]``.  Units: m for
displacement channels, N for force channels.

Noise comes from one seeded numpy Generator per instrument set, drawn in
fixed blocks, so a reading's noise depends only on the seed and on how many
readings came before it: the single-process reference and the rig's
building node produce the very same numbers.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pdtm_ros.core.jit_cache import njit

_BLOCK = 4096


@dataclass
class ChannelSpec:
    """Per-floor vectors for one kind of sensor."""

    sigma: np.ndarray  # noise standard deviation (m or N)
    bias: np.ndarray  # constant offset (m or N)
    range: np.ndarray  # full scale, +/- (m or N)
    bits: int  # A/D resolution over 2*range; 0 = no quantisation


@njit(cache=True, inline="always")
def _read(true, noise, sigma, bias, rng_, lsb, out):
    for i in range(true.shape[0]):
        y = true[i] + bias[i] + sigma[i] * noise[i]
        if y > rng_[i]:
            y = rng_[i]
        elif y < -rng_[i]:
            y = -rng_[i]
        if lsb[i] > 0.0:
            y = np.rint(y / lsb[i]) * lsb[i]  # round half to even, as llvm.rint
        out[i] = y


@njit(cache=True, inline="always")
def read_channels(x_true, f_true, noise, sig_d, bias_d, rng_d, lsb_d, sig_f, bias_f, rng_f, lsb_f, x_out, f_out):
    """One DAQ sample of both channel kinds: displacement (m) with ``noise[:n]``, force (N) with
    ``noise[n:]`` (one row of standard normals)."""
    n = x_true.shape[0]
    _read(x_true, noise[:n], sig_d, bias_d, rng_d, lsb_d, x_out)
    _read(f_true, noise[n:], sig_f, bias_f, rng_f, lsb_f, f_out)


class Instruments:
    """n displacement transducers and n load cells (one of each per floor)."""

    def __init__(self, displacement: ChannelSpec, force: ChannelSpec, seed: int):
        self.disp = displacement
        self.force = force
        self.n = len(displacement.sigma)
        self.rng = np.random.default_rng(seed)
        self._noise = np.empty((0, 2 * self.n))
        self._next = 0
        self.readings = 0
        self._lsb_d = self._lsb(displacement)
        self._lsb_f = self._lsb(force)
        self.x = np.zeros(self.n)
        self.f = np.zeros(self.n)
        self._views = None  # read_args() for the plain kernel (:meth:`_plain_views`)

    @staticmethod
    def _lsb(spec: ChannelSpec) -> np.ndarray:
        if spec.bits <= 0:
            return np.zeros_like(spec.range)
        return 2.0 * spec.range / (2 ** spec.bits)

    def read_args(self) -> tuple:
        """The channels' constants and output arrays, in :func:`read_channels`' order after ``noise``."""
        d, f = self.disp, self.force
        return (d.sigma, d.bias, d.range, self._lsb_d, f.sigma, f.bias, f.range, self._lsb_f, self.x, self.f)

    def _plain_views(self) -> tuple:
        """:meth:`read_args` as memoryviews (the plain kernel's fastest form of the same arrays)."""
        if self._views is None:
            self._views = tuple(memoryview(a) for a in self.read_args())
        return self._views

    def __getstate__(self):  # (copy, deepcopy, pickle: a memoryview is not copied; the copy makes its own)
        return {**self.__dict__, "_views": None}

    def noise_rows(self, m: int) -> np.ndarray:
        """The noise rows (m, 2n) of the next m readings, not yet consumed (:meth:`consume`).  Blocks
        are drawn in the same order and sizes whether rows are taken one by one or m at a time."""
        if self._next + m > len(self._noise):
            more = -(-(self._next + m - len(self._noise)) // _BLOCK)
            fresh = [self.rng.standard_normal((_BLOCK, 2 * self.n)) for _ in range(more)]
            self._noise = np.concatenate([self._noise[self._next:], *fresh])
            self._next = 0
        return self._noise[self._next:self._next + m]

    def consume(self, m: int) -> None:
        """m readings were taken with the rows :meth:`noise_rows` gave."""
        self._next += m
        self.readings += m

    def read(self, x_true: np.ndarray, f_true: np.ndarray, plain: bool = False):
        """One DAQ sample: (x measured (m), f measured (N)); arrays are reused, copy to keep.  ``plain``: the
        kernel as plain Python (the same numbers without loading numba, :mod:`.jit_cache`)."""
        row = self.noise_rows(1)[0]
        self.consume(1)
        if plain:  # the arrays as memoryviews: the kernel reads and writes them as Python floats
            x_true, f_true = np.asarray(x_true, dtype=float), np.asarray(f_true, dtype=float)
            read_channels.plain(memoryview(x_true), memoryview(f_true), memoryview(row), *self._plain_views())
        else:
            read_channels(x_true, f_true, row, *self.read_args())
        return self.x, self.f
