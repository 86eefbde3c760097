"""The F&F step written the straightforward way, with zero-padded FFTs.

This is the oracle the optimised :class:`ffloop.ff.engine.FastAndFurious` is tested
against, and the baseline its benchmark measures. It uses the same conventions and
parameters but plain numpy (or pyFFTW) transforms, one array expression per equation,
and allocates freely. It needs ``sampling * n_pupil_px`` to be an integer (the padded
grid size).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ffloop.atomicfile import write_atomic
from ffloop.ff.engine import FastAndFurious, FFGeometry, FFSettings
from ffloop.ff.ffgs import FFGS, GSSettings
from ffloop.optics.fourier import mft_matrix, point_reflect


class ReferenceFF:
    """Same inputs, outputs and state as the engine; zero-padded FFT transforms."""

    def __init__(self, geometry: FFGeometry, settings: FFSettings | None = None):
        # Reuse the engine's precomputed geometry (reference field, basis, windows) so
        # the two differ only in how each step is computed.
        self._engine = FastAndFurious(geometry, settings)
        e = self._engine
        self.settings = e.settings
        n, fov = e.n_pupil_px, e.fov_px
        pad = geometry.sampling_px_per_lod * n
        if abs(pad - round(pad)) > 1e-9:
            raise ValueError(f"sampling x pupil px = {pad} must be an integer for a padded FFT")
        self.n_pad = round(pad)
        self.n, self.fov = n, fov
        # The pupil grid is centred between pixels ((n-1)/2): a phase ramp makes the FFT
        # match that centre, so FT[A] is real as in the engine.
        k = np.fft.fftfreq(self.n_pad) * self.n_pad  # integer frequency index
        ramp = np.exp(2j * np.pi * k * (n - 1) / 2 / self.n_pad)
        self._ramp = np.outer(ramp, ramp)
        self.a = e.a
        self.a2 = e.a2
        self.basis = e.basis
        self.pupil = e.pupil
        self.iteration = 0
        # pyFFTW's plans replace them (FftwReferenceFF).
        self._fft2: Callable[[np.ndarray], np.ndarray] = np.fft.fft2
        self._ifft2: Callable[[np.ndarray], np.ndarray] = np.fft.ifft2
        if e.basis is not None:
            self._synth = e._synth.astype(float).reshape(-1, n, n)
        self.reset()

    def reset(self) -> None:
        self.iteration = 0
        self._command: np.ndarray = np.zeros((self.n, self.n))
        self._applied_prev = np.zeros((self.n, self.n))
        self._pe_prev = np.zeros((self.fov, self.fov))
        self._v_prev = np.sign(self.a)

    def _to_focal(self, pupil_map: np.ndarray) -> np.ndarray:
        """FT of a pupil map, cropped to the FOV around the zero-frequency pixel."""
        padded = np.zeros((self.n_pad, self.n_pad), dtype=complex)
        padded[: self.n, : self.n] = pupil_map
        spectrum = self._fft2(padded) * self._ramp / self.n**2 / self._engine.a0
        c, h = self.n_pad // 2, self.fov // 2
        return np.fft.fftshift(spectrum)[c - h : c - h + self.fov, c - h : c - h + self.fov]

    def _to_pupil(self, focal: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`_to_focal` for a field known only on the FOV."""
        full = np.zeros((self.n_pad, self.n_pad), dtype=complex)
        c, h = self.n_pad // 2, self.fov // 2
        full[c - h : c - h + self.fov, c - h : c - h + self.fov] = focal
        spectrum = np.fft.ifftshift(full) / self._ramp
        scale = self.n_pad**2 * self._engine.a0 / self._engine.geometry.sampling_px_per_lod**2
        pupil: np.ndarray = self._ifft2(spectrum)[: self.n, : self.n] * scale
        return pupil

    def step(self, image: np.ndarray, applied_rad: np.ndarray) -> np.ndarray:
        e, s = self._engine, self.settings
        for op in e.geometry.orientation:
            image = {"flip_x": image[:, ::-1], "flip_y": image[::-1, :], "transpose": image.T}[op]
        image = np.asarray(image, dtype=float)
        if e._recentre is not None:
            image = e._recentre[0] @ image @ e._recentre[1]
        scale = image.sum() / self.a2.sum()
        p = image / scale  # same window for image and reference: the FOV
        if s.filter == "adaptive":
            corner = e.radius_px > 0.45 * self.fov
            pairs = corner[:, :-1] & corner[:, 1:]
            diffs = (image[:, :-1] - image[:, 1:])[pairs]
            sigma = np.sqrt(np.mean(diffs**2) / 2) if s.noise_sigma is None else s.noise_sigma
            rc = e.filter.cutoff_radius_px(scale, sigma, s.snr_threshold)
            rc = round(rc / 0.05) * 0.05
            w = 1 / (1 + np.exp(np.clip((e.radius_px - rc) / s.filter_width_px, -60, 60)))
            p = w * p + (1 - w) * self.a2
        pr = point_reflect(p)
        pe, po = (p + pr) / 2, (p - pr) / 2
        core = e.radius_px <= 1.22 * e.geometry.sampling_px_per_lod
        strehl = np.clip((p[core] * self.a2[core]).sum() / (self.a2[core] ** 2).sum(), 0.05, 1.0)
        y = self.a * po / (2 * self.a2 + s.epsilon)
        vabs = np.sqrt(np.abs(pe - (strehl * self.a2 + y**2)))
        if self.iteration == 0:
            sign = np.sign(self.a)
        else:
            fd = self._to_focal(self.pupil * (applied_rad - self._applied_prev))
            vd, yd = fd.real, -fd.imag
            sign = np.sign((pe - self._pe_prev + vd**2 + yd**2 - 2 * y * yd) * vd)
            no_div = np.abs(vd) <= 1e-9
            sign[no_div] = np.sign(self._v_prev + vd)[no_div]
        v = sign * vabs
        if self.fov % 2 == 0:  # the first row and column of an even grid have no mirror
            v[0, :] = v[:, 0] = y[0, :] = y[:, 0] = 0.0
        self._pe_prev, self._v_prev = pe, v
        a_phi = self._to_pupil(v - 1j * y).real
        if self.basis is not None:
            coeffs = np.tensordot(self.basis * self.pupil, a_phi, axes=((1, 2), (0, 1)))
            correction = np.tensordot(coeffs, self._synth, axes=1)
        else:
            mask = self.pupil > 0
            m = a_phi * mask
            m = m - (m * self.pupil).sum() / self.pupil.sum() * mask
            correction = e._gauss @ m @ e._gauss.T
        self._applied_prev = applied_rad.copy()
        base = applied_rad if self.iteration == 0 else self._command  # the engine's law
        self.iteration += 1
        command: np.ndarray = (1 - s.leak) * base - s.gain * correction
        self._command = command
        return command


def fftw_wisdom_path() -> Path:
    """Where FFTW wisdom is kept between runs (``FFLOOP_CACHE`` or ~/.cache/ffloop)."""
    root = Path(os.environ.get("FFLOOP_CACHE", Path.home() / ".cache" / "ffloop"))
    return root / "fftw_wisdom.npy"


class FftwReferenceFF(ReferenceFF):
    """:class:`ReferenceFF` with pyFFTW plans made once and FFTW wisdom kept on disk."""

    def __init__(self, geometry: FFGeometry, settings: FFSettings | None = None, threads: int = 1):
        super().__init__(geometry, settings)
        import pyfftw

        path = fftw_wisdom_path()
        if path.exists():
            pyfftw.import_wisdom(tuple(np.load(path, allow_pickle=False)))
        shape = (self.n_pad, self.n_pad)
        self._fwd_in = pyfftw.empty_aligned(shape, dtype="complex128")
        self._inv_in = pyfftw.empty_aligned(shape, dtype="complex128")
        self._plan_fwd = pyfftw.FFTW(
            self._fwd_in,
            pyfftw.empty_aligned(shape, dtype="complex128"),
            axes=(0, 1),
            flags=("FFTW_MEASURE",),
            threads=threads,
        )
        self._plan_inv = pyfftw.FFTW(
            self._inv_in,
            pyfftw.empty_aligned(shape, dtype="complex128"),
            axes=(0, 1),
            direction="FFTW_BACKWARD",
            flags=("FFTW_MEASURE",),
            threads=threads,
        )
        # Synced: the next start loads this file unguarded, and processes may write it at once.
        wisdom = np.array(pyfftw.export_wisdom())
        write_atomic(path, lambda fh: np.save(fh, wisdom, allow_pickle=False))
        self._fft2 = self._run_fwd
        self._ifft2 = self._run_inv

    def _run_fwd(self, x: np.ndarray) -> np.ndarray:
        self._fwd_in[...] = x
        out: np.ndarray = self._plan_fwd()
        return out

    def _run_inv(self, x: np.ndarray) -> np.ndarray:
        self._inv_in[...] = x
        out: np.ndarray = self._plan_inv()  # pyFFTW normalises the backward transform by 1/N
        return out


class ReferenceFFGS(FFGS):
    """FF-GS with its GS iterations written the straightforward way: full complex
    matrix transforms in double precision, one numpy expression per step of the
    algorithm (the oracle of :mod:`ffloop.ff.gs_kernels`' folded, fused float32 ones)."""

    def __init__(
        self, geometry: FFGeometry, settings: FFSettings | None = None, gs: GSSettings | None = None
    ):
        super().__init__(geometry, settings, gs)
        n, fov, q = self.n_pupil_px, self.fov_px, geometry.sampling_px_per_lod
        self._fwd = mft_matrix(n, fov, q) / np.sqrt(self._a0)
        self._inv_m = mft_matrix(n, fov, q, inverse=True) * np.sqrt(self._a0)

    def _natural_image(self, focal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[w I, w] of one image (gs_kernels.take_ff's quadrant layout) on the frame's grid."""
        out = np.zeros((2, self.fov_px**2))
        keep = self._focal_weight.ravel() > 0
        out[:, self._focal_index.ravel()[keep]] = focal.reshape(2, -1)[:, keep]
        wi, w = out.reshape(2, self.fov_px, self.fov_px)
        return wi, w

    def _gs(self, applied: np.ndarray, primed: bool) -> tuple[bool, float, float, float]:
        m, inv, support = self._fwd, self._inv_m, self._support
        wi, window = self._natural_image(self._prev_focal if primed else self._focal)
        prev_wi, prev_window = self._natural_image(self._prev_focal)

        def focal(field: np.ndarray) -> np.ndarray:
            out: np.ndarray = m @ field @ m.T
            return out

        def modulus_change(
            f: np.ndarray, img_w: np.ndarray, w: np.ndarray
        ) -> tuple[float, np.ndarray]:
            m2 = np.abs(f) ** 2
            d = img_w - w * m2  # w (I - |F|^2)
            mod = np.sqrt(m2)
            with np.errstate(divide="ignore", invalid="ignore"):
                g = np.where(mod > 1e-12, np.sqrt(np.maximum(m2 + d, 0)) / mod - 1, 0.0)
            return float((d * d).sum()), f * g

        start = self.amplitude_estimate * np.exp(1j * self._phi_ff)
        rot = np.exp(-1j * (applied - self._applied_prev))
        f = focal(start)
        image_flux = float((wi + (1 - window) * self.a2).sum())  # the filtered image's
        model_flux = float((np.abs(f) ** 2).sum())
        if not (model_flux > 0.0 and image_flux > 0.0):
            return False, 0.0, 0.0, 0.0
        scale = np.sqrt(image_flux / model_flux)
        start, f = start * scale, f * scale
        amplitude = np.abs(start)
        field = start.copy()
        misfit_start = misfit = 0.0
        sample = amplitude
        n_iter = self.gs.n_gs_iterations
        for it in range(n_iter + 1):
            update = it < n_iter
            if it > 0:
                f = focal(field)
            misfit, df = modulus_change(f, wi, window)
            if update:
                field = (field + inv @ df @ inv.T) * support
            field = field * rot
            prev_misfit, df = modulus_change(focal(field), prev_wi, prev_window)
            misfit += prev_misfit
            if update:
                e = (field + inv @ df @ inv.T) * support
                sample = np.abs(e)
                with np.errstate(divide="ignore", invalid="ignore"):
                    field = np.where(sample > 1e-12, e * amplitude / sample, amplitude)
                field = field * support
            field = field * np.conj(rot)
            if it == 0:
                misfit_start = misfit
        self._ref_field, self._ref_start, self._ref_sample = field, start, sample
        scale = float((wi**2).sum() + (prev_wi**2).sum())  # sum (w I)^2
        return True, misfit_start, misfit, scale

    def _retrieved(self) -> tuple[np.ndarray, np.ndarray]:
        change = np.angle(self._ref_field * np.conj(self._ref_start)) * self._support
        return self._ref_sample.copy(), change
