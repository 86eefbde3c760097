"""FF-GS: the F&F step followed by Gerchberg-Saxton iterations on the last two images.

Korkiakoski et al. 2014 (Applied Optics 53, 4565) extend F&F with a Gerchberg-Saxton-style
error reduction that uses the two last images and the known phase change between them to
retrieve the pupil field, its amplitude included: F&F's assumptions of a small phase and a
real, even pupil then bend without breaking the estimate.

One step here:

1. F&F (:class:`~ffloop.ff.engine.FastAndFurious`, run inside) checks and normalises the
   image and gives its phase estimate ``phi_ff``; an image it refuses is refused here too.
2. Starting from ``A exp(i phi_ff)`` (``A``: the running amplitude estimate), each GS
   iteration replaces the modulus of the model's focal field by the measured one, first on
   the current image, then, through the known diversity ``delta`` (what the corrector
   really changed between the two images), on the previous one, and keeps the pupil field
   inside the pupil's support. Only the pixels the camera measures are corrected (the
   update is the inverse transform of the focal-plane change, not of a truncated field),
   and each pixel trusts the image as much as F&F's adaptive filter does (or would, with the
   filter off): where the filter cuts the noise, the model's own modulus is kept.
3. The retrieved phase is projected on F&F's modes and smoothed as F&F's estimate is; the
   integrator is F&F's (docs/control.md): ``command = (1 - leak) command - gain * estimate``,
   the same reset, resync, piston and global tip-tilt rules.

When the GS result is unreliable the step uses F&F's estimate instead and leaves the
amplitude estimate as it was. Unreliable, measurably: there is no previous image (the first
step after a reset); the adaptive filter trusts the image less far than the first dark ring
(``min_trusted_radius_lod``: low S/N, the core alone; with the filter off, the radius it
would trust, from F&F's noise estimate); or the GS field explains the two images no better
than F&F's start field did (relative misfit
``sum (w (I - |F|^2))^2 / sum (w I)^2`` over both images, ``w`` the filter's window, not
below ``max_misfit_ratio`` times the start's); or the diversity has too little even part to
tell GS's even change from its twin (``min_even_diversity_ratio``). Once F&F's Strehl
estimate says the loop has converged (``converged_strehl``), GS's change is weighted by how
much better it explains the pair, ``1 - misfit_gs / misfit_ff``, and, above an image S/N of
``converged_snr``, by ``converged_snr / S/N``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from ffloop.ff import gs_kernels, modal_kernels
from ffloop.ff.engine import FastAndFurious, FFGeometry, FFSettings
from ffloop.ff.smoothing import fwhm_to_sigma, gaussian_matrix
from ffloop.ff.tiptilt import modal_tip_tilt, zonal_tip_tilt

__all__ = ["FFGS", "GSSettings"]


@dataclass
class GSSettings:
    """FF-GS's own parameters (run-time, through :meth:`FFGS.update`).

    Attributes
    ----------
    n_gs_iterations : int
        GS iterations per step (each: two forward and two inverse transforms). 0 makes the
        engine F&F with an integrator of its own: nothing is retrieved.
    amplitude_weight : float
        Weight of each step's retrieved amplitude in the running average, in (0, 1]. The
        pupil amplitude is static while the phase moves, so averaging over frames beats
        the noise of one image pair down; 1 keeps only the last frame.
    amplitude_smoothing_px : float
        Gaussian sigma (pupil pixels) applied to each retrieved amplitude before it is
        averaged: the camera's field of view resolves the pupil only to about
        ``n_pupil / (fov / sampling)`` pixels, finer structure is noise.
    max_misfit_ratio : float
        The GS field is used only when its misfit of the two images is at most this
        fraction of the F&F start field's (see the module docstring), in (0, 1].
    min_trusted_radius_lod : float
        GS runs only when F&F's adaptive filter trusts the image out to this radius
        (lambda/D; the default, 1.22, is the first dark ring): with the core alone the two
        images hold too little to retrieve a field, and GS would fit the noise. With the
        filter off, the radius it would trust is read from F&F's noise estimate instead
        (the ring peaks of the reference PSF above ``snr_threshold`` times the noise).
    min_even_diversity_ratio : float
        The GS result is used only when the diversity's even part (pupil-weighted RMS) is at
        least this fraction of the even part of the change GS makes to F&F's estimate. An
        image pair tells an even phase from its twin (its opposite) only through the
        diversity's even part: with too little of it, GS grows the even part in whichever
        direction F&F's start had it (docs/paper-results.md). 0 turns the rule off.
    converged_strehl : float
        Once F&F's Strehl estimate of the image is at least this, the loop is taken as
        converged: F&F's estimate is then right to within its own error, and a GS change
        that explains the pair only a little better is mostly GS fitting what the model
        does not hold (pixels, sampling, noise), not the bench. The change is weighted by
        the misfit gain ``1 - misfit_gs / misfit_ff`` (docs/paper-results.md). Below it, and
        above 1 (off: the estimate saturates at about 1), the whole change is used.
    converged_snr : float
        Once converged, an image whose S/N (the reference's peak at the image's flux over
        F&F's noise estimate) is above this has GS's change weighted further by
        ``converged_snr / S/N`` (> 0). The misfit left at convergence that GS removes is
        then mostly the model's own error, which does not fall with the noise, while F&F's
        noise, the part of F&F's estimate GS's window removes, does (docs/paper-results.md:
        Table 1 row 9 against Fig. 5 at S/N 50 with the filter off).
    """

    n_gs_iterations: int = 2
    amplitude_weight: float = 0.1
    amplitude_smoothing_px: float = 1.0
    max_misfit_ratio: float = 1.0
    min_trusted_radius_lod: float = 1.22
    min_even_diversity_ratio: float = 0.3
    converged_strehl: float = 0.95
    converged_snr: float = 100.0

    def validate(self) -> None:
        if not (isinstance(self.n_gs_iterations, int) and 0 <= self.n_gs_iterations <= 50):
            raise ValueError(
                f"n_gs_iterations must be an integer 0 to 50, got {self.n_gs_iterations!r}"
            )
        if not 0.0 < self.amplitude_weight <= 1.0:
            raise ValueError(f"amplitude_weight must be in (0, 1], got {self.amplitude_weight}")
        if not 0.0 <= self.amplitude_smoothing_px <= 10.0:
            raise ValueError(
                f"amplitude_smoothing_px must be in [0, 10], got {self.amplitude_smoothing_px}"
            )
        if not 0.0 < self.max_misfit_ratio <= 1.0:
            raise ValueError(f"max_misfit_ratio must be in (0, 1], got {self.max_misfit_ratio}")
        if not 0.0 <= self.min_trusted_radius_lod <= 100.0:
            raise ValueError(
                f"min_trusted_radius_lod must be in [0, 100], got {self.min_trusted_radius_lod}"
            )
        if not 0.0 <= self.min_even_diversity_ratio <= 10.0:
            raise ValueError(
                f"min_even_diversity_ratio must be in [0, 10], got {self.min_even_diversity_ratio}"
            )
        if not 0.0 <= self.converged_strehl <= 2.0:
            raise ValueError(f"converged_strehl must be in [0, 2], got {self.converged_strehl}")
        if not self.converged_snr > 0.0:
            raise ValueError(f"converged_snr must be > 0, got {self.converged_snr}")


_GS_KEYS = frozenset(f.name for f in fields(GSSettings))


class FFGS:
    """F&F with Gerchberg-Saxton amplitude and phase retrieval (see the module docstring).

    Parameters
    ----------
    geometry : FFGeometry
        As for F&F; its pupil is the support and the first amplitude estimate.
    settings : FFSettings, optional
        The loop's settings (gain, leak, filter, ...), with F&F's meaning.
    gs : GSSettings, optional
        FF-GS's own parameters.

    Attributes
    ----------
    amplitude_estimate : numpy.ndarray
        (n, n) running pupil amplitude estimate, in [0, 1], zero outside the pupil.
    last_used_gs : bool
        Whether the last step's estimate came from GS (False: F&F's, see the fallback).
    last_misfit_ff, last_misfit_gs : float
        The last step's relative misfit of the two images by F&F's start field and by the
        GS field (NaN when GS did not run).
    last_gs_weight : float
        The weight the last step gave GS's change (1: all of it, less once converged, see
        ``converged_strehl`` and ``converged_snr``; 0 when the estimate is F&F's).
    last_trusted_radius_px : float
        How far GS trusted the last image (focal pixels): the adaptive filter's cut-off,
        or with the filter off the one it would have had (``min_trusted_radius_lod``).
    """

    def __init__(
        self, geometry: FFGeometry, settings: FFSettings | None = None, gs: GSSettings | None = None
    ):
        self.settings = settings or FFSettings()
        self.settings.validate()
        self.gs = gs or GSSettings()
        self.gs.validate()
        # The inner F&F estimates from zero at every step with unit gain and no leak: its
        # command is then minus its estimate. The integrator here is FF-GS's own.
        self._ff = FastAndFurious(geometry, self._inner_settings(self.settings))
        ff = self._ff
        self.geometry = geometry
        self.n_pupil_px = n = ff.n_pupil_px
        self.fov_px = fov = ff.fov_px
        self.pupil = ff.pupil
        self.a2 = ff.a2
        self._a2_peak = float(ff.a2.max())
        self.basis = ff.basis
        self._support = (self.pupil > 0).astype(float)

        # Transforms: F = M E M^T / a0 is the focal field in units of the reference's
        # (a(0) = 1); E += a0 N dF N^T corrects the pupil field by a focal-plane change
        # (M, N: ffloop.optics.fourier.mft_matrix, forward and inverse). They run folded
        # by parity (gs_kernels), in single precision: GS corrects F&F's estimate by a
        # fraction of a radian, far above float32's resolution.
        q = geometry.sampling_px_per_lod
        self._a0 = ff.a0
        self._mats = self._folded_matrices(n, fov, q, ff.a0)
        nh, na = (n + 1) // 2, (fov + 1) // 2
        self._pupil_index, pupil_weight = gs_kernels.quadrant_index(n, focal=False)
        self._pupil_axis = gs_kernels.axis_map(n, focal=False)
        self._focal_index, focal_weight = gs_kernels.quadrant_index(fov, focal=True)
        self._focal_weight = focal_weight.astype(np.float32)
        self._focal_weight_flat = self._focal_weight.ravel()
        # take_ff's tables: each quadrant pixel's camera-frame index, radius class and a^2
        focal_index = self._focal_index.ravel()
        self._focal_source = ff.orientation_index[focal_index]
        self._focal_radius = ff.filter.radius_class.ravel()[focal_index]
        self._focal_ref = ff.a2.ravel()[focal_index]
        # An even frame is folded half a pixel off the axis (gs_kernels): the transforms'
        # coordinates are shifted by half a pixel, and the field carries the tilt that
        # undoes the shift, added to the start's phase.
        x = (np.arange(n) - (n - 1) / 2) / n
        shift = 0.0 if fov % 2 else 0.5 / q
        tilt = 2 * np.pi * shift * (x[:, None] + x[None, :])

        # The estimate: F&F's modes, projected in the pupil-weighted metric and smoothed
        # as F&F smooths its synthesis; with no basis, the zonal map smoothed alike.
        sigma = fwhm_to_sigma(ff.smoothing_fwhm_px)
        self._gauss = gaussian_matrix(n, sigma)
        self._gauss_t = np.ascontiguousarray(self._gauss.T)
        w = self.pupil.ravel()
        if self.basis is not None:
            b = self.basis.reshape(len(self.basis), -1)
            gram = (b * w) @ b.T
            # float32, as F&F's own projection: the estimate's noise is far above it.
            self._project = np.ascontiguousarray(np.linalg.solve(gram, b * w), dtype=np.float32)
            smoothed = np.stack([self._gauss @ m @ self._gauss_t for m in self.basis])
            self._synth = np.ascontiguousarray(smoothed.reshape(len(b), -1), dtype=np.float32)
            self.coefficients = np.zeros(len(b))
            free_q, _ = modal_tip_tilt(self.basis, self.pupil, self._synth)
            self._free_q = np.ascontiguousarray(free_q, dtype=np.float32)
        else:
            self.coefficients = np.zeros(0)
            self._zonal_tt = zonal_tip_tilt(self.pupil)
            self._zonal_tt_w = self._zonal_tt * self.pupil.ravel()
        self._pupil_w = (w / w.sum()).reshape(n, n)

        f64 = np.zeros
        # gs_kernels.retrieve's pupil-grid inputs, packed (views below)
        self._natural = f64((gs_kernels.NATURAL_PLANES, n, n))
        self._phi_ff = self._natural[gs_kernels.PHI]
        self._phi_ff_flat = self._phi_ff.ravel()
        self._natural[gs_kernels.TILT] = tilt
        self._applied_prev = self._natural[gs_kernels.APPLIED_PREV]
        self.amplitude_estimate = self._natural[gs_kernels.AMPLITUDE_ESTIMATE]
        self._command = f64((n, n))
        self._estimate = f64((n, n))
        self._zeros = f64((n, n))
        self._estimate_flat, self._command_flat = self._estimate.ravel(), self._command.ravel()
        self._applied_prev_flat = self._applied_prev.ravel()
        self._set_amplitude_smoothing(self.gs.amplitude_smoothing_px)

        # Work arrays: the GS iterations' in quadrant layout (gs_kernels), float32.
        def f32(*shape: int) -> np.ndarray:
            return np.zeros(shape, dtype=np.float32)

        # Its pupil side, packed as gs_kernels.retrieve takes it (views below).
        k = gs_kernels
        self._pupil_q = f32(k.PUPIL_PLANES, 4, nh, nh)
        self._field, self._start = (
            self._pupil_q[k.FIELD : k.FIELD + 2],
            self._pupil_q[k.START : k.START + 2],
        )
        self._rot = self._pupil_q[k.ROT : k.ROT + 2]
        self._amp_q, self._sample_q = self._pupil_q[k.AMPLITUDE], self._pupil_q[k.SAMPLE]
        self._support_q, self._pupil_weight = self._pupil_q[k.SUPPORT], self._pupil_q[k.WEIGHT]
        self._pupil_weight[...] = pupil_weight
        gs_kernels.quadrant_gather(self._support, self._pupil_index, pupil_weight, self._support_q)

        # This step's image and the previous one's, swapped each step: [w I, w] in quadrant
        # layout (gs_kernels.take_ff), and (flux, sum (w I)^2).
        self._focal, self._prev_focal = f32(2, 4, na, na), f32(2, 4, na, na)
        self._image_stats = self._prev_image_stats = (0.0, 0.0)
        self._gs_work = f32(gs_kernels.work_size(nh, na))
        self._product = f32(2, n * n)  # E conj(start), natural layout
        self._pwork, self._pwork2 = f64((n, n)), f64((n, n))
        self._change32 = np.zeros(n * n, dtype=np.float32)
        self._coeff = np.zeros(len(self.coefficients), dtype=np.float32)
        self._amp_sample = f64((n, n))
        self._phase32 = np.zeros((n, n), dtype=np.float32)
        self._support_idx = np.flatnonzero(self._support.ravel() > 0)
        self._ranked = np.zeros(self._support_idx.size)
        self._rank_90 = int(0.9 * (self._ranked.size - 1))
        self.reset()

    # -- settings ------------------------------------------------------------------

    @staticmethod
    def _folded_matrices(n: int, fov: int, q: float, a0: float) -> np.ndarray:
        """The folded transforms' matrices (gs_kernels.retrieve's ``mats``).

        Along one axis, the forward transform's entry for focal coordinate ``+u_a`` and
        pupil pixel ``j < n / 2`` is ``exp(-2 pi i u_a x_j) / (n sqrt(a0))`` (A its real part,
        B its imaginary part); the inverse's is ``exp(+2 pi i u_a x_j) sqrt(a0) / q``.
        """
        x = (np.arange((n + 1) // 2) - (n - 1) / 2) / n
        # the focal half indices (gs_kernels.quadrant_index): distances 0 .. fov // 2 from
        # the axis on an odd frame, half a pixel more on an even one (folded off the axis)
        u = (np.arange((fov + 1) // 2) + (0.0 if fov % 2 else 0.5)) / q
        arg = 2 * np.pi * np.outer(u, x)
        fwd = np.exp(-1j * arg) / (n * np.sqrt(a0))
        inv = np.exp(1j * arg) * np.sqrt(a0) / q  # (na, nh): the inverse transposed
        mats = np.stack([fwd.real, fwd.imag, inv.real, inv.imag]).astype(np.float32)
        return np.concatenate([mats.ravel(), mats.transpose(0, 2, 1).ravel()])

    @staticmethod
    def _inner_settings(settings: FFSettings) -> FFSettings:
        return FFSettings(**{**settings.__dict__, "gain": 1.0, "leak": 0.0})

    def update(self, **changes: object) -> None:
        """Change run-time settings: F&F's (gain, leak, epsilon, filter, ...) and FF-GS's
        (:class:`GSSettings`), all validated before any is applied."""
        gs_changes = {k: v for k, v in changes.items() if k in _GS_KEYS}
        ff_changes = {k: v for k, v in changes.items() if k not in _GS_KEYS}
        trial = FFSettings(**{**self.settings.__dict__, **ff_changes})
        trial.validate()
        trial_gs = GSSettings(**{**self.gs.__dict__, **gs_changes})
        trial_gs.validate()
        self._ff.update(**self._inner_settings(trial).__dict__)
        self.settings, self.gs = trial, trial_gs
        self._set_amplitude_smoothing(trial_gs.amplitude_smoothing_px)

    def _set_amplitude_smoothing(self, sigma_px: float) -> None:
        self._amp_gauss = gaussian_matrix(self.n_pupil_px, sigma_px)
        self._amp_gauss_t = np.ascontiguousarray(self._amp_gauss.T)

    # -- the Engine's read-outs, F&F's -----------------------------------------------

    @property
    def iteration(self) -> int:
        return self._ff.iteration

    @property
    def last_strehl(self) -> float:
        return self._ff.last_strehl

    @property
    def last_cutoff_px(self) -> float:
        return self._ff.last_cutoff_px

    @property
    def last_noise_sigma(self) -> float:
        return self._ff.last_noise_sigma

    # -- loop state ----------------------------------------------------------------

    def reset(self) -> None:
        """Forget the loop history (the amplitude estimate is kept: the pupil has not
        changed); the next step integrates from the applied command."""
        self._ff.reset()
        self._from_applied = True
        self._have_prev = False
        self.coefficients[:] = 0.0
        if not self.amplitude_estimate.any():
            self.amplitude_estimate[...] = np.clip(self.pupil, 0.0, 1.0)
        self.last_used_gs = False
        self.last_gs_weight = 0.0
        self.last_misfit_ff = float("nan")
        self.last_misfit_gs = float("nan")
        self.last_trusted_radius_px = float("nan")

    # F&F's rule on the same two attributes (``_command``, ``_from_applied``): one law.
    resync = FastAndFurious.resync

    # -- the step ------------------------------------------------------------------

    def _ff_estimate(self, image: np.ndarray, applied: np.ndarray) -> None:
        """Run the inner F&F step; leaves its estimate in ``_phi_ff`` and ``_estimate``
        and its image as GS reads it in ``_focal`` (raises
        ValueError, changing nothing here, for an image F&F refuses)."""
        ff = self._ff
        if ff._from_applied:  # after a reset; otherwise take_ff left its command at zero
            ff.resync(self._zeros)
        command = ff.step(image, applied)
        # (the frame's orientation is in take_ff's source table, built once)
        frame, _, flux_scale, windowed = ff.step_image_source()
        f = ff.filter
        if self.settings.filter == "adaptive":
            self.last_trusted_radius_px = ff.last_cutoff_px
        else:
            # No filter for F&F: GS still trusts each pixel as the filter would, from F&F's
            # noise estimate of this image (unfiltered, it fits the noise of the outer rings).
            self.last_trusted_radius_px = f.cutoff_radius_px(flux_scale, self._noise_sigma())
            f.update_table(self.last_trusted_radius_px, self.settings.filter_width_px)
            windowed = True  # that window, applied as take_ff reads the frame
        # phi_ff, the step's estimate until GS replaces it, and the image as GS reads it
        self._image_stats = gs_kernels.take_ff(
            command,
            frame,
            flux_scale,
            f.table,
            windowed,
            self._focal_source,
            self._focal_radius,
            self._focal_ref,
            self._focal_weight_flat,
            self._phi_ff,
            self._estimate,
            self._focal,
        )

    def step(self, image: np.ndarray, applied_rad: np.ndarray) -> np.ndarray:
        """One FF-GS iteration (arguments and result as :meth:`FastAndFurious.step`)."""
        applied = np.ascontiguousarray(applied_rad, dtype=float)
        if applied.shape != self._command.shape:
            raise ValueError(f"applied command must have shape {self._command.shape}")
        self._ff_estimate(image, applied)
        s = self.settings
        self.last_used_gs = False
        self.last_gs_weight = 0.0
        self.last_misfit_ff = self.last_misfit_gs = float("nan")
        self.coefficients[:] = self._ff.coefficients
        if self._have_prev and self.gs.n_gs_iterations > 0 and self._trusted_far_enough():
            self._retrieve(applied)
        # F&F's control law, the one kernel (it also keeps ``applied`` for the diversity).
        modal_kernels.integrate(
            applied.ravel(),
            self._estimate_flat,
            float(s.gain),
            float(s.leak),
            self._from_applied,
            self._command_flat,
            self._applied_prev_flat,
        )
        self._from_applied = False
        # this image is the next step's previous one
        self._focal, self._prev_focal = self._prev_focal, self._focal
        self._prev_image_stats = self._image_stats
        self._have_prev = True
        return self._command

    def _trusted_far_enough(self) -> bool:
        """Whether the filter trusts the image out to ``min_trusted_radius_lod`` (with the
        filter off: would trust, from F&F's noise estimate of this image)."""
        reach_lod = self.last_trusted_radius_px / self.geometry.sampling_px_per_lod
        return bool(reach_lod >= self.gs.min_trusted_radius_lod)

    def _gs(self, applied: np.ndarray, primed: bool) -> tuple[bool, float, float, float]:
        """The GS iterations from ``A exp(i phi_ff)`` on the two images (gs_kernels.retrieve):
        (ran, misfit of the start field, misfit of the retrieved one, their scale). With
        ``primed`` (:meth:`prime`) the previous image stands in for the current one too.
        After a run, :meth:`_retrieved` gives the amplitude sample and the change of phase."""
        focal, (flux, signal) = self._focal, self._image_stats
        if primed:
            focal, (flux, signal) = self._prev_focal, self._prev_image_stats
        ran, misfit_start, misfit, scale = gs_kernels.retrieve(
            self.gs.n_gs_iterations,
            flux,
            signal + self._prev_image_stats[1],
            self._natural,
            applied,
            self._pupil_axis,
            self._pupil_q,
            focal,
            self._prev_focal,
            self._focal_weight,
            self._mats,
            self._gs_work,
        )
        return bool(ran), float(misfit_start), float(misfit), float(scale)

    def _retrieved(self) -> tuple[np.ndarray, np.ndarray]:
        """After :meth:`_gs`: the retrieved amplitude (natural layout, float64, changed by
        the caller) and the retrieved change of phase ``arg(E conj(start))`` on the
        support (float64)."""
        index, weight = self._pupil_index, self._pupil_weight
        gs_kernels.unfold_result(
            self._field,
            self._start,
            self._sample_q,
            index,
            weight,
            self._product,
            self._amp_sample,
        )
        w32 = self._phase32
        np.arctan2(self._product[1], self._product[0], out=w32.ravel())
        np.multiply(w32, self._support, out=self._pwork)
        return self._amp_sample, self._pwork

    def _retrieve(self, applied: np.ndarray, commit: bool = True) -> None:
        """The GS iterations from F&F's estimate. With ``commit``, a reliable result
        updates the estimate (``_estimate``, from F&F's) and the amplitude estimate;
        without, the previous image stands in for the current one (:meth:`prime`)."""
        ran, misfit_start, misfit, signal = self._gs(applied, primed=not commit)
        if not ran or not commit:
            return
        self.last_misfit_ff = misfit_start / max(signal, 1e-300)
        self.last_misfit_gs = misfit / max(signal, 1e-300)
        if not misfit <= self.gs.max_misfit_ratio * misfit_start:
            return  # GS explains the images no better than F&F: F&F's estimate stands
        sample, change = self._retrieved()
        self._add_projected(change)
        w = self._pupil_w
        diversity_even = gs_kernels.even_rms(applied, self._applied_prev, w)
        change_even = gs_kernels.even_rms(self._estimate, self._phi_ff, w)
        if diversity_even < self.gs.min_even_diversity_ratio * change_even:
            # the pair cannot tell GS's even change from its twin: F&F's estimate stands
            np.copyto(self._estimate, self._phi_ff)
            self.coefficients[:] = self._ff.coefficients
            return
        if self._ff.last_strehl >= self.gs.converged_strehl:
            snr_weight = min(1.0, self.gs.converged_snr / self._image_snr())
            self._weigh_change(snr_weight * (1.0 - misfit / misfit_start))
        else:
            self.last_gs_weight = 1.0
        self.last_used_gs = True
        self._update_amplitude(sample)

    def _image_snr(self) -> float:
        """The last image's S/N as F&F sees it: the reference's peak at the image's flux
        over the noise (``noise_sigma``, or F&F's estimate from the corners)."""
        noise = self._noise_sigma()
        return self._ff.last_flux_scale * self._a2_peak / noise if noise > 0 else float("inf")

    def _noise_sigma(self) -> float:
        """The image's noise: ``noise_sigma``, or F&F's estimate from the last frame's corners."""
        noise = self.settings.noise_sigma
        return self._ff.last_noise_sigma if noise is None else noise

    def _weigh_change(self, weight: float) -> None:
        """Keep ``weight`` of GS's change to F&F's estimate (estimate and coefficients)."""
        weight = min(max(weight, 0.0), 1.0)
        gs_kernels.blend(self._estimate_flat, self._phi_ff_flat, weight)
        gs_kernels.blend(self.coefficients, self._ff.coefficients, weight)
        self.last_gs_weight = weight

    def _add_projected(self, change: np.ndarray) -> None:
        """Add the smoothed modal (or zonal) synthesis of the phase ``change`` to the
        estimate, global piston and (with global_tip_tilt = "ignore") tip-tilt left out."""
        ignore = self.settings.global_tip_tilt == "ignore"
        if self.basis is not None:
            gs_kernels.add_modal_change(
                change.ravel(),
                self._project,
                self._free_q if ignore else self._free_q[:0],
                self._synth,
                self.coefficients,
                self._estimate.ravel(),
                self._change32,
                self._coeff,
            )
            return
        change -= float(np.vdot(change, self._pupil_w)) * self._support
        np.matmul(self._gauss, change, out=self._pwork2)
        np.matmul(self._pwork2, self._gauss_t, out=change)
        if ignore:
            flat = change.ravel()
            flat -= (self._zonal_tt_w @ flat) @ self._zonal_tt
        self._estimate += change

    def _update_amplitude(self, sample: np.ndarray) -> None:
        """Average the retrieved amplitude ``sample`` (changed), smoothed and scaled so
        that its 90th percentile over the support is 1 (the image gives the shape, not the
        transmission; a percentile, not the peak, so that one bright blur does not dim the
        rest), into the estimate, clipped to [0, 1] on the support."""
        gs_kernels.update_amplitude(
            sample,
            self._amp_gauss,
            self._amp_gauss_t,
            self._support,
            self._support_idx,
            self._ranked,
            self._rank_90,
            float(self.gs.amplitude_weight),
            self.amplitude_estimate,
            self._pwork2,
        )

    def prime(self, applied_rad: np.ndarray) -> None:
        """Warm F&F's step and the GS transforms without changing any state."""
        self._ff.prime(applied_rad)
        if self._have_prev and self.gs.n_gs_iterations > 0:
            applied = np.ascontiguousarray(applied_rad, dtype=float)
            self._retrieve(applied, commit=False)
