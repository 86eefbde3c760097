"""The Fast & Furious step: one focal-plane image in, one pupil-plane correction out.

Implements Eqs. 1-7 of Wilby et al. 2018 with the practical steps of their Sect. 2.2:
adaptive focal-plane filter, modal projection, DM-like smoothing, gain and leak.
Pure: arrays in, arrays out, no I/O, no clocks. All work arrays and transform matrices
are made once in ``__init__``; :meth:`FastAndFurious.step` allocates nothing.

Symbols follow the paper: ``a`` the reference focal field FT[A] (real, even), ``p`` the
image normalised to ``a**2`` on the same window, ``p_e``/``p_o`` its even/odd parts under
point reflection through the optical axis, ``y`` the odd field, ``v`` the even field.

One class, a little over 600 lines: most of it is ``__init__`` and ``_pack`` laying out the
buffers ``step`` reads; the kernels, frame handling and settings are in their own modules.
"""

from __future__ import annotations

import numpy as np

from ffloop.ff import kernels, modal_kernels
from ffloop.ff.focal_filter import RC_STEP_PX, AdaptiveFilter
from ffloop.ff.frame import (
    SubPixelShift,
    WindowedCentroid,
    cell_slots,
    corner_runs,
    focal_slots,
    orientation_index,
)
from ffloop.ff.modal_layout import aligned_zeros, fold_quadrants, pack, parity_factors
from ffloop.ff.settings import (  # the engine's inputs, importable from here as they were
    DM_ACTUATORS_ACROSS,
    FILTER_NAMES,
    GLOBAL_TIP_TILT,
    ORIENTATION_OPS,
    FFGeometry,
    FFSettings,
    dm_smoothing_fwhm_px,
)
from ffloop.ff.smoothing import fwhm_to_sigma, gaussian_matrix, smooth_maps
from ffloop.ff.tiptilt import modal_tip_tilt, zonal_tip_tilt
from ffloop.optics.fourier import (
    focal_coordinates,
    mft_folded,
    mft_matrix,
    point_reflect_index,
    shift_matrix,
)
from ffloop.optics.modes import modal_basis

__all__ = [
    "DM_ACTUATORS_ACROSS",
    "FILTER_NAMES",
    "GLOBAL_TIP_TILT",
    "MIN_FLUX_SNR",
    "ORIENTATION_OPS",
    "FFGeometry",
    "FFSettings",
    "FastAndFurious",
    "dm_smoothing_fwhm_px",
]

MIN_FLUX_SNR = 3.0  # total image flux over its noise (sigma * sqrt(n_pixels))
# A frame whose total flux is within a few noise sigmas of zero would set the
# normalisation, and so the loop gain, at random: it is rejected (the loop holds).
_REJECTED = {
    kernels.NO_FLUX: "image has no positive flux",
    kernels.LOW_FLUX: "image flux too low for a reliable normalisation",
}


RECENTRE_CORE_LOD = 1.5  # lambda/D: the smallest disc the recentring centroid reads


class FastAndFurious:
    """Sequential phase-diversity wavefront estimator and integrator.

    Call :meth:`step` with each new image and the command that was actually applied on
    the corrector while it was exposed; it returns the next command to request.

    The control law (docs/control.md). The diversity is what the device really applied
    between the last two images. The integrator is the engine's own command:
    ``command = (1 - leak) command - gain * estimate``, the estimate being the smoothed
    synthesis of the measured mode coefficients (or, with no basis, the smoothed zonal map
    over the pupil). So the command lives in the span of the smoothed modes plus whatever
    was on the corrector when the loop (re)started: the first step after :meth:`reset` and
    the step after :meth:`resync` integrate from ``applied`` instead, which keeps what the
    device held (nothing is lost at a restart) and bounds the integrator by what a limited
    device really did (no wind-up). Leak and gain act on the whole command. Global piston
    is outside the basis (the image cannot see it); modes in ``free`` (global tip-tilt
    when ``global_tip_tilt = "ignore"``) are taken out of every estimate before it is
    integrated, so the loop never acts on them.
    """

    def __init__(self, geometry: FFGeometry, settings: FFSettings | None = None):
        self.geometry = g = geometry
        self.settings = settings or FFSettings()
        self.settings.validate()
        n, fov, q = g.pupil.shape[0], g.fov_px, g.sampling_px_per_lod
        self.n_pupil_px = n
        self.fov_px = fov
        self.pupil = np.ascontiguousarray(g.pupil, dtype=float)

        # Transforms, normalised so that a(0) = 1 (reference PSF peak 1).
        fy = mft_matrix(n, fov, q)
        iy = mft_matrix(n, fov, q, inverse=True)
        a = (fy @ self.pupil @ fy.T).real
        self.a0 = float(a[fov // 2, fov // 2])
        # The diversity is real: its transform goes by parity blocks through one folded
        # axis (kernels.diversity_transform), the 1/a0 split over both axes. The modal
        # step does it in float32 (modal_kernels.F32_SLOTS): the diversity only decides the sign
        # of v, and float32 halves the transform's data and doubles its SIMD width.
        # Only the distances |u| some slot has: an even grid's unpaired first row and
        # column (|u| = fov / 2) have none, and 16 rows suit the SIMD width better than 17.
        # Stored transposed, (2, nh, na): kernels.diversity_transform_t.
        na = (fov + 1) // 2
        fwd = np.stack(mft_folded(n, fov, q))[:, :na] / np.sqrt(self.a0)
        self._fwd_t = np.ascontiguousarray(fwd.transpose(0, 2, 1))
        nh = self._fwd_t.shape[1]
        self._quad = np.zeros((4, na, na))
        self._dwork = np.zeros(kernels.diversity_work_size(n, na, nh))
        self.a = a / self.a0
        self.a2: np.ndarray = self.a**2
        self.reference_psf = self.a2
        self.a2_sum = float(self.a2.sum())  # normalisation window = the whole FOV

        u = focal_coordinates(fov, q)
        self.radius_px = np.hypot(u[:, None], u[None, :]) * q
        core = self.radius_px <= 1.22 * q
        self._core_idx = np.flatnonzero(core)
        self._core_ref = self.a2.ravel()[self._core_idx]
        self._core_norm = float(self._core_ref @ self._core_ref)
        # Corners (outside the inscribed circle) give the noise estimate, from
        # differences of horizontal neighbours (both in the corner region).
        corner = self.radius_px > 0.45 * fov
        pairs = corner[:, :-1] & corner[:, 1:]
        iy_, ix_ = np.nonzero(pairs)
        self._corner_pairs = np.stack([iy_ * fov + ix_, iy_ * fov + ix_ + 1], axis=1)
        self.filter = f = AdaptiveFilter(self.a2, self.radius_px, self.settings.snr_threshold)
        # The filter's constants in one array: [peak radii, log heights, distinct radii,
        # (max r_c, r_c step, n peaks, n radii)].
        n_peaks, n_radii = f.peak_radii_px.size, f.radii_px.size
        self._filt = np.zeros((4, max(n_peaks, n_radii, 4)))
        self._filt[0, :n_peaks] = f.peak_radii_px
        self._filt[1, :n_peaks] = f.log_heights
        self._filt[2, :n_radii] = f.radii_px
        self._filt[3, :4] = f.max_rc_px, RC_STEP_PX, n_peaks, n_radii

        # Index gathers instead of flips: no allocation per frame.
        self._reflect_idx = point_reflect_index((fov, fov))
        self._orient_idx = orientation_index((fov, fov), g.orientation)
        # The step reads the camera image where these land: no oriented copy per frame.
        self._corner_src = corner_runs(self._orient_idx[self._corner_pairs])
        self._core = np.stack(
            [self._orient_idx[self._core_idx], f.radius_class.ravel()[self._core_idx]]
        )
        fwhm = g.synthesis_fwhm_px
        self.basis = modal_basis(g.basis, n, self.pupil, g.n_zernike, g.pupil_rotation_deg)
        # The fields are computed once per pixel pair (v is even, y odd): on one slot per
        # pair, then one per self-symmetric pixel, each slot with its pixels, radius
        # class, place in the diversity's parity blocks and signs (kernels.fields).
        ks, rs = focal_slots(self._reflect_idx, fov)
        # A field of view wider than the pupil grid (MITHIC's 100 px on 40) projects in
        # the pupil plane, after the fields' inverse transform by parity blocks
        # (modal_kernels.pupil_quadrants): far less data than the focal-plane matrices,
        # which were most of that step's memory traffic. Its slots are taken with k on the
        # side the cell layout reads (frame.cell_slots), so that the step's fields write
        # the parity blocks directly (kernels.fields_cells).
        nh = (n + 1) // 2
        n_folded = ks.size + np.count_nonzero(ks != rs)  # v on every slot, y on the pairs
        pupil_plane = self.basis is not None and n_folded > 4 * nh * nh
        if pupil_plane:
            ks, rs = cell_slots(self._reflect_idx, fov)
        n_v = ks.size
        self._n_pairs = h = int(np.count_nonzero(ks != rs))
        self._pair_lo, self._pair_hi, self._self_idx = ks[:h], rs[:h], ks[h:]
        iy_, ix_ = np.divmod(ks, fov)
        c = fov // 2
        sy, sx = np.where(iy_ >= c, 1.0, -1.0), np.where(ix_ >= c, 1.0, -1.0)
        na = self._quad.shape[1]
        if max(np.abs(iy_ - c).max(), np.abs(ix_ - c).max()) >= na:
            raise ValueError("a slot lies beyond the diversity transform's distances")
        self._slot_idx = np.stack(
            [
                ks,
                rs,
                f.radius_class.ravel()[ks],
                np.abs(iy_ - c) * na + np.abs(ix_ - c),
                self._orient_idx[ks],
                self._orient_idx[rs],
            ]
        ).astype(np.int64)
        # [a^2, y gain (set with epsilon), a, sy sx, sx, sy] per slot.
        self._slot_const = np.stack(
            [self.a2.ravel()[ks], np.zeros(n_v), self.a.ravel()[ks], sy * sx, sx, sy]
        )
        # The pupil-plane step reads its slots from tables laid out by distance cell
        # (kernels.fields_cells), [p_e, v] of the last step kept in that layout too.
        self._cell_src, self._cell_const, self._cell_place = self._cell_layout(na, pupil_plane)
        n_state = self._cell_const.shape[1] if pupil_plane else n_v
        self._pstate = np.zeros((2, n_state))  # [p_e, v] of the last step
        self._swork = np.zeros((3 if pupil_plane else 4, n_state))
        self._folded = np.zeros(n_v + h)  # [v on each slot, y on each pair slot]
        oy, ox = g.reference_offset_px
        self._recentre = None
        if oy or ox:
            self._recentre = (shift_matrix(fov, -oy), shift_matrix(fov, -ox).T.copy())
        # global_tip_tilt = "ignore" recentres each image onto the reference, by the
        # centroid inside what the last step's filter trusted (_recentre_radius_px).
        ref_cam = np.empty(fov * fov)
        ref_cam[self._orient_idx] = self.a2.ravel()
        self.reference_image = ref_cam.reshape(fov, fov)  # the flat model's, as the camera sees it
        self._shift = SubPixelShift(fov)
        self._centroid = WindowedCentroid(self.reference_image, self.radius_px, self._shift)
        self._core_px = RECENTRE_CORE_LOD * q
        self._disc_px = 0.45 * fov
        self.last_recentre_px = (0.0, 0.0)

        # Focal-plane state [image, v, y]: the image as normalise() leaves it, v and y on
        # the grid for the no-basis path. The step does not copy its frame: it keeps the
        # array it read (the caller's, or the recentred copy) for ``image``.
        self._fstate = np.zeros((3, fov * fov))
        self._step_frame = self._fstate[0]
        self._image_scale: float | None = None  # the step's flux scale, for _step_frame
        self._image_filtered = False

        # Reconstruction: modal projection of FT^-1[v - i y] and smoothed synthesis.
        self.smoothing_fwhm_px = fwhm
        inv_scale = self.a0
        self._correction = np.zeros(n * n)
        if self.basis is not None:
            n_modes = self.basis.shape[0]
            # c_i = Re(sum G_i (v - i y)), G_i = iy^T (w B_i) iy (w: pupil weight): projected
            # where the fields have fewer values (pupil_plane: [T_ee, T_oo] from v,
            # [T_eo, T_oe] from y, modal_kernels.pupil_quadrants).
            if pupil_plane:
                inv = np.stack([iy.real, iy.imag])[:, :nh, c : c + na]  # (2, nh, na)
                # Stored transposed, (2, na, nh): modal_kernels.quadrant_transforms.
                self._inv = np.ascontiguousarray(inv.transpose(0, 2, 1), dtype=np.float32)
                self._iwork = np.zeros(4 * na * (na + nh), dtype=np.float32)
                self._pquad = np.zeros((4, nh, nh), dtype=np.float32)
                self._cell_idx, self._cell_coef = self._cell_tables(na)
                ee, eo, oe, oo = fold_quadrants(self.basis * self.pupil * inv_scale)
                proj_v, proj_y = np.hstack([ee, -oo]), np.hstack([eo, oe])
            else:
                self._inv, self._pquad = (np.zeros((0, 0, 0), dtype=np.float32) for _ in "ab")
                self._iwork = np.zeros(0, dtype=np.float32)
                self._cell_idx = np.zeros((0, 0), dtype=np.int32)
                self._cell_coef = np.zeros((0, 0), dtype=np.float32)
                weighted = self.basis * self.pupil
                gmat = np.einsum("yk,myx,xl->mkl", iy, weighted, iy, optimize=True) * inv_scale
                pv, py = gmat.real.reshape(n_modes, -1), gmat.imag.reshape(n_modes, -1)
                # v is even and y odd: fold each pixel pair onto its slot (kernels.fields).
                lo, hi = self._pair_lo, self._pair_hi
                proj_v = np.hstack([pv[:, lo] + pv[:, hi], pv[:, self._self_idx]])
                proj_y = py[:, lo] - py[:, hi]
            smoothed = smooth_maps(self.basis, fwhm)
            # The plain synthesis matrix, for ReferenceFF; the step uses its parity factors.
            self._synth = np.ascontiguousarray(smoothed.reshape(n_modes, -1), dtype=np.float32)
            self.coefficients: np.ndarray = np.zeros(n_modes, dtype=np.float32)
            factors = parity_factors(proj_v, proj_y, smoothed.reshape(n_modes, -1))
            self._proj_v, self._proj_y, self._lift = factors.proj_v, factors.proj_y, factors.lift
            self._synth_e, self._synth_o = factors.synth_e, factors.synth_o
            self._synth_cols = factors.synth_cols
            n_input = max(self._pquad.size, self._folded.size)
            self._fwork = np.zeros(factors.work_size(n_input), dtype=np.float32)
            self._free_q, self._free_maps = modal_tip_tilt(self.basis, self.pupil, self._synth)
        else:
            inv = iy * np.sqrt(inv_scale)  # split the scale over both sides
            self._inv_r, self._inv_i = (
                np.ascontiguousarray(inv.real),
                np.ascontiguousarray(inv.imag),
            )
            self._inv_tr, self._inv_ti, self._inv_tmp = (np.empty((n, fov)) for _ in range(3))
            self._inv_tmp2 = np.empty((n, n))
            self._map = self._correction.reshape(n, n)
            self._mask = (self.pupil > 0).astype(float)
            self._pupil_sum = float(self.pupil.sum())
            self._gauss = gaussian_matrix(n, fwhm_to_sigma(fwhm))
            self._gauss_t = np.ascontiguousarray(self._gauss.T)
            self.coefficients = np.zeros(0)
            self._iwork = np.zeros(0, dtype=np.float32)
            self._zonal_tt = zonal_tip_tilt(self.pupil)

        # Work arrays.
        self._tmp = np.empty((fov, fov))
        self._applied_prev = np.zeros((n, n))
        self._command = np.zeros((n, n))
        self._shifted = np.empty((fov, fov))
        if self.basis is not None:
            self._pack()
        self._bind_views()
        # y = a p_o / (2 a^2 + eps): the ratio is fixed until epsilon changes.
        self._set_epsilon(self.settings.epsilon)
        self.reset()

    def _pack(self) -> None:
        """Move the modal step's arrays into one aligned buffer per dtype (the slots of
        modal_kernels.F64_SLOTS, I32_SLOTS and F32_SLOTS; the attributes become views of them):
        the compiled step then takes six arrays instead of thirty, and a fresh engine's
        arrays sit at the same alignment (bitwise-reproducible vectorised sums). The
        diversity transform's arrays are cast to float32 here."""
        f = self.filter
        self._scalars = np.array([self.a2_sum, self._core_norm, MIN_FLUX_SNR])
        owners = {  # slot: (object, attribute)
            "filt": (self, "_filt"),
            "w_table": (f, "table"),
            "w_key": (f, "table_key"),
            "applied_prev": (self, "_applied_prev"),
            "pupil": (self, "pupil"),
            "fwd_t": (self, "_fwd_t"),
            "dwork": (self, "_dwork"),
            "quad": (self, "_quad"),
            "slot_const": (self, "_slot_const"),
            "cell_const": (self, "_cell_const"),
            "core_ref": (self, "_core_ref"),
            "fstate": (self, "_fstate"),
            "pstate": (self, "_pstate"),
            "swork": (self, "_swork"),
            "folded": (self, "_folded"),
            "lift": (self, "_lift"),
            "correction": (self, "_correction"),
            "command": (self, "_command"),
            "scalars": (self, "_scalars"),
            "corner": (self, "_corner_src"),
            "slot_idx": (self, "_slot_idx"),
            "cell_src": (self, "_cell_src"),
            "core": (self, "_core"),
            "cols": (self, "_synth_cols"),
            "cell_idx": (self, "_cell_idx"),
            "cell_coef": (self, "_cell_coef"),
            "inv": (self, "_inv"),
            "iwork": (self, "_iwork"),
            "pquad": (self, "_pquad"),
            "proj_v": (self, "_proj_v"),
            "proj_y": (self, "_proj_y"),
            "synth_e": (self, "_synth_e"),
            "synth_o": (self, "_synth_o"),
            "fwork": (self, "_fwork"),
            "coefficients": (self, "coefficients"),
            "free_q": (self, "_free_q"),
            "free_maps": (self, "_free_maps"),
        }
        dtypes: list[tuple[tuple[str, ...], type]] = [
            (modal_kernels.F64_SLOTS, np.float64),
            (modal_kernels.I32_SLOTS, np.int32),
            (modal_kernels.F32_SLOTS, np.float32),
        ]
        # What this engine's step does not read is packed empty (prime() copies the
        # buffers whole, to warm them): the frame state, and on each projection's path
        # the other one's slot tables and fields.
        unread = {"fstate"}
        unread |= (
            {"slot_const", "folded", "cell_idx", "cell_coef"}
            if self._cell_place.size
            else {"cell_const"}
        )

        def packed(slot: str) -> np.ndarray:
            a: np.ndarray = getattr(*owners[slot])
            return np.zeros((*a.shape[:-1], 0), a.dtype) if slot in unread else a

        groups = [(slots, t, {s: packed(s) for s in slots}) for slots, t in dtypes]
        buffers, views, layout = pack(groups)
        for slot, view in views.items():
            if slot not in unread:
                setattr(*owners[slot], view)
        self._f64, self._i32, self._f32 = buffers
        self._prime_f64: np.ndarray | None = None  # prime()'s copies, made at its first call
        self._prime_f32: np.ndarray | None = None
        self._prime_image = np.zeros(0)
        self._layout = layout

    def _cell_layout(self, na: int, pupil_plane: bool) -> tuple[np.ndarray, ...]:
        """kernels.fields_cells' tables: (1, na^2 + 3) int [the radius class of each cell,
        then (base, step_y, step_x): the camera index of cell (|u_y|, |u_x|)'s first pixel
        is base + |u_y| step_y + |u_x| step_x, its second pair's base + |u_y| step_y -
        |u_x| step_x, and a pixel k's mirror 2 base - k]; [a^2, gain, a] at each slot's
        place (its cell, plus na^2 for a cell's second pair, whose pixel k lies at
        -|u_x|), zero at the fillers of the cells on an axis; and each slot's place.
        Empty without pupil_plane."""
        if not pupil_plane:
            return np.zeros((1, 0), np.int32), np.zeros((3, 0)), np.zeros(0, np.int64)
        nb = na * na
        cells, sx, sy = self._slot_idx[3], self._slot_const[4], self._slot_const[5]
        if np.any(sy < 0):
            raise ValueError("pupil-plane slots must have their pixel k at +|u_y|")
        place = cells + nb * (sx < 0)
        if np.unique(place).size != place.size:
            raise ValueError("two slots at one place of the cell layout")
        # The orientation is a composition of flips and transposes: affine in (row, column).
        fov, c = self.fov_px, self.fov_px // 2
        orient = self._orient_idx.reshape(fov, fov)
        step_y, step_x = int(orient[1, 0] - orient[0, 0]), int(orient[0, 1] - orient[0, 0])
        base = int(orient[0, 0]) + c * (step_y + step_x)
        iy, ix = np.divmod(np.arange(fov * fov), fov)
        if not np.array_equal(
            self._orient_idx, orient[0, 0] + (iy * step_y + ix * step_x)
        ) or not np.array_equal(self._slot_idx[5], 2 * base - self._slot_idx[4]):
            raise ValueError("the camera orientation is not a composition of flips and transposes")
        uy, ux = np.divmod(place % nb, na)
        side = np.where(place < nb, 1, -1)
        if not np.array_equal(self._slot_idx[4], base + uy * step_y + side * ux * step_x):
            raise ValueError("a pupil-plane slot is not at its cell's place")
        cls = np.zeros(2 * nb, np.int64)
        cls[place] = self._slot_idx[2]
        second = place[place >= nb]
        if not np.array_equal(cls[second], cls[second - nb]):
            raise ValueError("a cell's two pairs lie at different radii")
        src = np.concatenate([cls[:nb], [base, step_y, step_x]]).astype(np.int32)[None]
        const = np.zeros((3, 2 * nb))
        const[:, place] = self._slot_const[:3]
        return src, const, place

    def _cell_tables(self, na: int) -> tuple[np.ndarray, np.ndarray]:
        """modal_kernels.pupil_quadrants' gather tables: for each distance cell
        (|u_y|, |u_x|) its (at most two) slots' places in the folded fields and their
        weights in the cells' parity blocks [Vee, Voo, Yoe, Yeo]."""
        qs = self._slot_idx[3]
        n_v, h = qs.size, self._n_pairs
        order = np.argsort(qs, kind="stable")
        cell = qs[order]
        rank = np.arange(n_v) - np.searchsorted(cell, cell)  # 0 or 1 within its cell
        if rank.max(initial=0) > 1:
            raise ValueError("a distance cell holds more than two slots")
        nb = na * na
        idx = np.zeros((4, nb), dtype=np.int32)  # a missing slot: place 0, weight 0
        coef = np.zeros((8, nb), dtype=np.float32)
        pair = order < h
        sysx, sx, sy = self._slot_const[3:6, order]
        idx[rank, cell] = order
        idx[2 + rank[pair], cell[pair]] = n_v + order[pair]
        multiplicity = np.where(pair, 2.0, 1.0)  # a pair's two pixels, or one
        coef[rank, cell] = multiplicity
        coef[2 + rank, cell] = multiplicity * sysx
        coef[4 + rank[pair], cell[pair]] = 2.0 * sy[pair]
        coef[6 + rank[pair], cell[pair]] = 2.0 * sx[pair]
        return idx, coef

    def _bind_views(self) -> None:
        """Named views of the packed arrays (rebound after :meth:`_pack`)."""
        fov = self.fov_px
        self._p: np.ndarray = self._fstate[0].reshape(fov, fov)
        self._vy = self._fstate[1:].reshape(2, fov, fov)  # [v, y]
        self._pe_prev, self._v_prev = self._pstate
        # The slot constants the step reads: the cell layout's when it has one.
        self._field_const = self._cell_const if self._cell_const.size else self._slot_const
        self._applied_prev_flat = self._applied_prev.ravel()
        self._command_flat = self._command.ravel()
        self._pupil_flat = self.pupil.ravel()

    @property
    def orientation_index(self) -> np.ndarray:
        """(fov * fov,) flat index in the camera frame of each pixel of the F&F frame (the
        geometry's orientation; fixed for the engine's life: the engine's own array, not to be
        written)."""
        return self._orient_idx

    @property
    def a2_sum(self) -> float:
        """Sum of a^2 over the normalisation window (the FOV)."""
        return self._a2_sum

    @a2_sum.setter
    def a2_sum(self, value: float) -> None:
        self._a2_sum = float(value)
        if hasattr(self, "_scalars"):  # the modal step reads its packed copy
            self._scalars[0] = self._a2_sum

    # -- configuration -------------------------------------------------------------

    def _set_epsilon(self, epsilon: float) -> None:
        a, a2 = self._slot_const[2], self._slot_const[0]
        np.divide(a, 2 * a2 + epsilon, out=self._slot_const[1])
        if self._cell_place.size:
            self._cell_const[1, self._cell_place] = self._slot_const[1]
        self._epsilon = epsilon

    def update(self, **changes: object) -> None:
        """Change run-time settings (gain, leak, epsilon, filter, ...), validated first."""
        trial = FFSettings(**{**self.settings.__dict__, **changes})
        trial.validate()
        self.settings = trial
        if trial.epsilon != self._epsilon:
            self._set_epsilon(trial.epsilon)

    def resync(self, command_rad: np.ndarray | None = None) -> None:
        """Set what the next step integrates from: ``command_rad``, or, by default, the
        command the next step is told was applied (after a limit clipped or refused the
        last command, so that the integrator does not wind up past what the device did)."""
        if command_rad is None:
            self._from_applied = True
            return
        command = np.asarray(command_rad, dtype=float)
        if command.shape != self._command.shape:
            raise ValueError(f"command must have shape {self._command.shape}")
        np.copyto(self._command, command)
        self._from_applied = False

    def reset(self) -> None:
        """Forget the loop history: the next step is a first iteration, integrating from
        the command it is told was applied."""
        self._from_applied = True
        self.iteration = 0
        self._applied_prev[:] = 0.0
        self._pe_prev[:] = 0.0
        np.sign(self._field_const[2], out=self._v_prev)  # sign(v0) = sign(a)
        self.coefficients[:] = 0.0
        self.last_strehl = float("nan")
        self.last_cutoff_px = float("nan")
        self.last_noise_sigma = float("nan")

    # -- the step ------------------------------------------------------------------

    def _frame(self, image: np.ndarray) -> np.ndarray:
        """The image as a flat float array, moved to the reference centre if it is offset,
        or, when global tip-tilt is left to another loop, its centroid moved onto the
        reference's (a tip-tilt F&F must not see: far from its zero point the small-phase
        estimate of every other mode is biased, and the bias would be integrated)."""
        src = np.ascontiguousarray(image, dtype=float).ravel()
        recentre = self._recentre
        if self.settings.global_tip_tilt == "ignore":
            dy, dx = self._centroid.offset(
                src.reshape(self._tmp.shape), self._recentre_radius_px(), self._disc_px
            )
            self.last_recentre_px = (dy, dx)
            return self._shift.move(src.reshape(self._tmp.shape), dy, dx, self._shifted).ravel()
        if recentre is not None:
            sy, sx_t = recentre
            img = src.reshape(self._tmp.shape)
            np.matmul(np.matmul(sy, img, out=self._tmp), sx_t, out=self._shifted)
            src = self._shifted.ravel()
        return src

    def _recentre_radius_px(self) -> float:
        """The disc the recentring centroid reads: what the last step's adaptive filter
        trusted, at least the core, at most the inscribed disc (the whole disc without a
        filter or before a step)."""
        cutoff = self.last_cutoff_px
        if not np.isfinite(cutoff):
            return self._disc_px
        return float(min(max(cutoff, self._core_px), self._disc_px))

    def normalise(self, image: np.ndarray) -> float:
        """Copy ``image`` into the F&F frame (``self.image``) and normalise it.

        Image and reference are normalised on the same window (the FOV): sum(p) = sum(a^2).
        Returns the flux scale (image units per reference unit); also sets
        ``last_noise_sigma`` (image units, estimated from the corners).
        """
        scale, sigma = kernels.gather_normalise(
            self._frame(image),
            self._orient_idx,
            self.a2_sum,
            self._corner_src,
            self._fstate[0],
        )
        if scale <= 0.0:
            raise ValueError(_REJECTED[kernels.NO_FLUX])
        noise = sigma if self.settings.noise_sigma is None else self.settings.noise_sigma
        if scale * self.a2_sum < MIN_FLUX_SNR * noise * self.fov_px:
            raise ValueError(_REJECTED[kernels.LOW_FLUX])
        self.last_noise_sigma = sigma
        self._image_scale = None
        self._image_filtered = False
        return scale

    @property
    def image(self) -> np.ndarray:
        """The last normalised (and filtered) image, in the F&F frame.

        After a step it is made from the frame that step was given, not from a copy (the
        step spares itself one): read it before the caller overwrites that array."""
        p = self._p
        if self._image_scale is not None:  # the step reads the camera image at its slots
            p = self._step_frame[self._orient_idx].reshape(p.shape) / self._image_scale
        if not self._image_filtered:
            return p
        # The step filters the pixel pairs, not the image: apply its window here.
        w = self.filter.table[self.filter.radius_class]
        filtered: np.ndarray = self.a2 + w * (p - self.a2)
        return filtered

    @property
    def last_flux_scale(self) -> float:
        """The last stepped image's flux over the reference's (what the adaptive filter's
        reach is read from, with ``last_noise_sigma``); nan before a step."""
        return float("nan") if self._image_scale is None else self._image_scale

    def filtered_image(self, image_out: np.ndarray, window_out: np.ndarray) -> None:
        """:attr:`image` and the filter's window of the last step (ones with no filter)
        into the given (fov, fov) float arrays, without allocating (as :attr:`image`, from
        the frame the last step was given)."""
        if self._image_scale is None:  # normalise() alone: no step has filtered it
            np.copyto(image_out, self.image)
            window_out[...] = 1.0
            return
        frame, orient, scale, windowed = self.step_image_source()
        kernels.filtered_image(
            frame,
            orient,
            scale,
            self.filter.table,
            self.filter.radius_class.ravel(),
            self.a2.ravel(),
            windowed,
            image_out.ravel(),
            window_out.ravel(),
        )

    def step_image_source(self) -> tuple[np.ndarray, np.ndarray, float, bool]:
        """What :meth:`filtered_image` reads (``kernels.filtered_image``), for an engine
        that reads the image in its own compiled code (FF-GS): the frame the last step was
        given (flat; not a copy), the flat index in it of each pixel of the F&F frame, the
        flux scale the step divided it by, and whether the window
        ``filter.table[filter.radius_class]`` applies. Only after a step."""
        if self._image_scale is None:
            raise RuntimeError("no step has read an image yet")
        return self._step_frame, self._orient_idx, self._image_scale, self._image_filtered

    def step(self, image: np.ndarray, applied_rad: np.ndarray) -> np.ndarray:
        """One F&F iteration.

        Parameters
        ----------
        image : (fov, fov) background-subtracted focal-plane image, camera orientation
        applied_rad : (n, n) command actually on the corrector while ``image`` was
            exposed (after clipping, wrapping, quantisation), rad at the F&F wavelength

        Returns
        -------
        (n, n) array: the next command to request. It is an internal buffer, valid
        until the next call; copy it to keep it.
        """
        s = self.settings
        f = self.filter
        applied = np.ascontiguousarray(applied_rad, dtype=float).ravel()
        frame = self._frame(image)
        adaptive = s.filter == "adaptive"
        noise = -1.0 if s.noise_sigma is None else float(s.noise_sigma)
        self._image_filtered = False
        if self.basis is not None:
            # One compiled call for the whole step: no Python between the stages.
            status, scale, sigma, rc, strehl = self._step_modal(
                frame, applied, self._f64, self._f32, self.iteration > 0, self._from_applied
            )
        else:
            status, scale, sigma, rc, strehl = kernels.focal_stages(
                frame,
                self.a2_sum,
                self._corner_src,
                MIN_FLUX_SNR,
                adaptive,
                noise,
                float(s.snr_threshold),
                float(s.filter_width_px),
                self._filt,
                f.table,
                f.table_key,
                self.iteration > 0,
                applied,
                self._applied_prev_flat,
                self._pupil_flat,
                self._fwd_t,
                self._dwork,
                self._quad,
                self._slot_idx,
                self._slot_const,
                self._core,
                self._core_ref,
                self._core_norm,
                self._fstate,
                self._pstate,
                self._swork,
                self._folded,
                self._iwork,  # empty: no basis, no pupil-plane projection
                True,
            )
        self._step_frame = frame
        self._image_scale = scale if scale > 0.0 else 1.0
        if status != kernels.OK:
            raise ValueError(_REJECTED[status])
        self._image_filtered = adaptive
        self.last_noise_sigma = sigma
        if s.filter == "adaptive":
            self.last_cutoff_px = rc
        self.last_strehl = strehl
        if self.basis is None:
            correction = self._reconstruct().ravel()
            if s.global_tip_tilt == "ignore":
                tt = self._zonal_tt
                correction -= ((tt * self._pupil_flat) @ correction) @ tt
            modal_kernels.integrate(
                applied,
                correction,
                float(s.gain),
                float(s.leak),
                self._from_applied,
                self._command_flat,
                self._applied_prev_flat,
            )
        self._from_applied = False
        self.iteration += 1
        return self._command

    def _step_modal(
        self,
        frame: np.ndarray,
        applied: np.ndarray,
        f64: np.ndarray,
        f32: np.ndarray,
        have_diversity: bool,
        from_applied: bool,
    ) -> tuple[int, float, float, float, float]:
        """modal_kernels.step_modal on these float buffers (the engine's, or prime()'s copies)."""
        s = self.settings
        noise = -1.0 if s.noise_sigma is None else float(s.noise_sigma)
        return modal_kernels.step_modal(
            frame,
            applied,
            f64,
            self._i32,
            f32,
            self._layout,
            s.filter == "adaptive",
            noise,
            float(s.snr_threshold),
            float(s.filter_width_px),
            have_diversity,
            float(s.gain),
            float(s.leak),
            from_applied,
            s.global_tip_tilt == "ignore",
        )

    def prime(self, applied_rad: np.ndarray) -> None:
        """Run the compiled step on copies of its state, on the reference PSF, and forget
        the result.

        In the daemon a step runs once per command (the loop waits for each to settle), and
        starts with its code and data out of the caches, several times slower than back to
        back; primed just before the frame that will drive it, it finds them in cache
        (``docs/performance.md``, third pass). Nothing of the
        engine changes: state, command, coefficients and estimates are as they were. The
        no-basis path (numpy between its compiled stages) is not primed.
        """
        if self.basis is None:
            return
        if self._prime_f64 is None:  # reset by _pack
            self._prime_f64 = aligned_zeros(self._f64.size, np.float64)
            self._prime_f32 = aligned_zeros(self._f32.size, np.float32)
            self._prime_image = np.ascontiguousarray(self.a2, dtype=float).ravel() * 1e4
        assert self._prime_f32 is not None
        np.copyto(self._prime_f64, self._f64)  # reads every array the step reads: warm
        np.copyto(self._prime_f32, self._f32)
        applied = np.ascontiguousarray(applied_rad, dtype=float).ravel()
        self._step_modal(
            self._prime_image, applied, self._prime_f64, self._prime_f32, True, self._from_applied
        )

    def _reconstruct(self) -> np.ndarray:
        """No modal basis: A Phi = Re FT^-1[v - i y] (Eq. 7) over the pupil, smoothed."""
        v, y = self._vy
        ir, ii = self._inv_r, self._inv_i
        t_r, t_i, m = self._inv_tr, self._inv_ti, self._map
        np.matmul(ir, v, out=t_r)
        t_r += np.matmul(ii, y, out=t_i)  # Re(iy f), f = v - i y
        np.matmul(ii, v, out=t_i)
        t_i -= np.matmul(ir, y, out=self._inv_tmp)  # Im(iy f)
        np.matmul(t_r, ir.T, out=m)
        m -= np.matmul(t_i, ii.T, out=self._inv_tmp2)
        m *= self._mask
        piston = float(np.vdot(m, self.pupil)) / self._pupil_sum
        m -= np.multiply(self._mask, piston, out=self._inv_tmp2)  # no global piston
        np.matmul(self._gauss, m, out=self._inv_tmp2)
        np.matmul(self._inv_tmp2, self._gauss_t, out=m)
        return m
