"""ShackHartmannModel (slopes, valid mask, reconstructor) and the SaxoActuator sinks."""

from __future__ import annotations

import math
import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq
from astropy.io import fits
from saxo_gateway import PIXEL_SCALE, SaxoGateway

from ffloop.drivers.errors import ActuatorError, CommandRejected
from ffloop.drivers.saxo import SaxoActuator
from ffloop.drivers.shack_hartmann import ARCSEC_PER_RAD, ShackHartmannModel, mask_digest

N = 48
WAVELENGTH_NM = 1536.0


def grid() -> tuple[np.ndarray, np.ndarray]:
    c = (N - 1) / 2
    yy, xx = np.mgrid[0:N, 0:N].astype(float)
    return xx - c, yy - c


@pytest.fixture(scope="module")
def model() -> ShackHartmannModel:
    return ShackHartmannModel(pixel_scale_arcsec_per_px=PIXEL_SCALE, wavelength_nm=WAVELENGTH_NM)


# ---------------------------------------------------------------------- slopes
def test_a_pure_tilt_gives_uniform_slopes_of_the_right_magnitude(model: ShackHartmannModel) -> None:
    # A tilt deflecting the beam by 0.1 arcsec: phase = 2 pi / lambda * angle * x (metres).
    angle_rad = 0.1 / ARCSEC_PER_RAD
    x, _ = grid()
    x_m = x * 8.0 / N
    phase = 2 * math.pi / (WAVELENGTH_NM * 1e-9) * angle_rad * x_m
    slopes = model.slopes(phase)
    assert slopes.shape == (2, model.n_valid)
    np.testing.assert_allclose(slopes[0], 0.1 / PIXEL_SCALE, rtol=1e-12)
    np.testing.assert_allclose(slopes[1], 0.0, atol=1e-12)


def test_a_y_tilt_gives_y_slopes(model: ShackHartmannModel) -> None:
    _, y = grid()
    slopes = model.slopes(0.05 * y)
    np.testing.assert_allclose(slopes[1], 0.05 * model.px_per_rad_per_pixel, rtol=1e-12)
    np.testing.assert_allclose(slopes[0], 0.0, atol=1e-12)


def test_piston_gives_zero_slopes(model: ShackHartmannModel) -> None:
    np.testing.assert_allclose(model.slopes(np.full((N, N), 3.7)), 0.0, atol=1e-12)


def test_slopes_scale_with_wavelength_and_pixel_scale() -> None:
    x, _ = grid()
    base = ShackHartmannModel(pixel_scale_arcsec_per_px=0.4, wavelength_nm=1000.0)
    other = ShackHartmannModel(pixel_scale_arcsec_per_px=0.2, wavelength_nm=2000.0)
    np.testing.assert_allclose(other.slopes(0.1 * x), 4.0 * base.slopes(0.1 * x), rtol=1e-12)


def test_focus_gives_radial_slopes(model: ShackHartmannModel) -> None:
    x, y = grid()
    slopes = model.slopes(0.01 * (x * x + y * y))
    rows, cols = np.nonzero(model.valid_mask)
    pitch = model.pitch_px
    xc = -N / 2 + (cols + 0.5) * pitch
    yc = -N / 2 + (rows + 0.5) * pitch
    expected = 0.02 * np.stack([xc, yc]) * model.px_per_rad_per_pixel  # grad of a r^2
    # the bilinear interpolant of r^2 is exact at the samples only: a small, bounded error
    np.testing.assert_allclose(slopes, expected, rtol=0, atol=0.01 * model.px_per_rad_per_pixel)
    assert np.abs(slopes).max() > 0.4 * model.px_per_rad_per_pixel


# ---------------------------------------------------------------------- geometry
def test_valid_mask_of_40x40_with_14_percent_obscuration(model: ShackHartmannModel) -> None:
    mask = model.valid_mask
    assert mask.shape == (40, 40)
    # pi/4 * (40^2 - 5.6^2) = 1232 fully-lit equivalents; SAXO uses 1240 valid subapertures
    assert 1200 <= model.n_valid <= 1260
    assert model.n_valid == 1240
    np.testing.assert_array_equal(mask, mask[::-1, :])
    np.testing.assert_array_equal(mask, mask[:, ::-1])
    np.testing.assert_array_equal(mask, mask.T)
    assert not mask[19:21, 19:21].any()  # the central obscuration
    assert not mask[0, 0] and mask[20, 0]
    clear = ShackHartmannModel(pixel_scale_arcsec_per_px=PIXEL_SCALE, obscuration=0.0)
    assert clear.n_valid > model.n_valid and clear.valid_mask[19:21, 19:21].all()
    strict = ShackHartmannModel(pixel_scale_arcsec_per_px=PIXEL_SCALE, illumination_threshold=0.99)
    assert strict.n_valid < model.n_valid


def test_explicit_valid_mask_overrides_the_rule() -> None:
    mask = np.zeros((40, 40), dtype=bool)
    mask[10:30, 10:30] = True
    model = ShackHartmannModel(pixel_scale_arcsec_per_px=PIXEL_SCALE, valid_mask=mask)
    assert model.n_valid == 400
    assert model.mask_sha256 == mask_digest(mask)
    with pytest.raises(ValueError):
        ShackHartmannModel(pixel_scale_arcsec_per_px=PIXEL_SCALE, valid_mask=np.ones((40, 41)))
    with pytest.raises(ValueError):
        ShackHartmannModel(pixel_scale_arcsec_per_px=PIXEL_SCALE, valid_mask=np.zeros((40, 40)))


@pytest.mark.parametrize(
    ("kwargs", "expected"),
    [
        ({"rotation_deg": 90.0}, (0.0, -1.0)),
        ({"rotation_deg": 180.0}, (-1.0, 0.0)),
        ({"flip_x": True}, (-1.0, 0.0)),
        ({"flip_y": True}, (1.0, 0.0)),
    ],
)
def test_registration_turns_the_slopes(
    kwargs: dict[str, object], expected: tuple[float, float]
) -> None:
    model = ShackHartmannModel(pixel_scale_arcsec_per_px=PIXEL_SCALE, **kwargs)  # type: ignore[arg-type]
    x, _ = grid()
    slopes = model.slopes(0.1 * x) / (0.1 * model.px_per_rad_per_pixel)
    np.testing.assert_allclose(slopes[0], expected[0], atol=1e-9)
    np.testing.assert_allclose(slopes[1], expected[1], atol=1e-9)


# ---------------------------------------------------------------------- reconstructor
def test_projection_keeps_what_the_sensor_sees(model: ShackHartmannModel) -> None:
    x, y = grid()
    r = np.hypot(x, y)
    interior = (r < N / 2 - 2) & (r > 0.14 * N / 2 + 2)
    for phase in (0.1 * x, 0.1 * y, 0.002 * (x * x - y * y)):
        projected = model.project(phase)
        np.testing.assert_allclose(model.slopes(projected), model.slopes(phase), atol=1e-8)
        error = projected - phase
        error -= error[interior].mean()
        # away from the pupil edges the sensed phase is reproduced to about a percent
        assert np.std(error[interior]) < 0.02 * np.std(phase[interior])
        assert np.abs(error[interior]).max() < 0.03 * np.abs(phase[interior]).max()
    np.testing.assert_allclose(model.project(np.full((N, N), 2.0)), 0.0, atol=1e-9)


def test_projection_is_idempotent(model: ShackHartmannModel) -> None:
    phase = np.random.default_rng(5).normal(size=(N, N))
    once = model.project(phase)
    np.testing.assert_allclose(model.project(once), once, rtol=0, atol=1e-6)
    assert np.linalg.norm(once) < np.linalg.norm(phase)  # white noise is not all seen
    assert model.n_modes < np.count_nonzero(model.gradient_matrix.getnnz(axis=0))


def test_reconstruct_is_the_truncated_modal_least_squares(model: ShackHartmannModel) -> None:
    # The one-product pseudo-inverse equals the eigenmode form it was folded from.
    slopes = model.slopes(np.random.default_rng(9).normal(size=(N, N)))
    ops = model._recon()
    coefficients = ops.modes.T @ (ops.reduced_t @ (slopes.ravel() / model.px_per_rad_per_pixel))
    expected = np.zeros(N * N)
    expected[ops.used] = ops.modes @ (coefficients * ops.inverse_eigenvalues)
    tolerance = 1e-6 * np.abs(expected).max()  # float64 rounding, amplified by small eigenvalues
    np.testing.assert_allclose(model.reconstruct(slopes).ravel(), expected, rtol=0, atol=tolerance)


def test_reconstruct_checks_the_shape(model: ShackHartmannModel) -> None:
    with pytest.raises(ValueError):
        model.reconstruct(np.zeros((2, model.n_valid + 1)))
    with pytest.raises(ValueError):
        model.slopes(np.zeros((N, N + 1)))


def test_offsets_are_the_slopes_in_float32_clipped_or_refused_at_the_limit(
    model: ShackHartmannModel,
) -> None:
    limited = ShackHartmannModel(pixel_scale_arcsec_per_px=PIXEL_SCALE, max_slope_px=0.5)
    phase = np.random.default_rng(4).normal(size=(N, N))
    slopes = limited.slopes(phase)
    assert np.abs(slopes).max() > 0.5  # the limit matters for this phase
    out = np.full((2, limited.n_valid), 7.0, dtype=np.float32)
    assert not model.offsets_into(phase, "refuse", out)  # no limit: the slopes as they are
    np.testing.assert_array_equal(out, model.slopes(phase).astype(np.float32))
    assert limited.offsets_into(phase, "clip", out)
    np.testing.assert_array_equal(out, np.clip(slopes, -0.5, 0.5).astype(np.float32))
    untouched = np.full_like(out, 7.0)
    with pytest.raises(CommandRejected, match="max_slope_px"):
        limited.offsets_into(phase, "refuse", untouched)
    assert np.all(untouched == 7.0)  # nothing written: nothing could be sent
    with pytest.raises(ValueError):
        model.offsets_into(np.zeros((N, N + 1)), "clip", out)


# ---------------------------------------------------------------------- actuator
def tilt_command(px: float, model: ShackHartmannModel) -> np.ndarray:
    """A phase giving x slopes of ``px`` SH pixels."""
    x, _ = grid()
    return px / model.px_per_rad_per_pixel * x


def test_slope_limit_clips_and_reports(tmp_path: Path) -> None:
    with SaxoActuator(
        sink="file",
        sink_dir=tmp_path,
        pixel_scale_arcsec_per_px=PIXEL_SCALE,
        max_slope_px=0.3,
        stroke_rad=100.0,
    ) as saxo:
        applied = saxo.apply(tilt_command(0.5, saxo.model), 7)
        assert applied.clipped
        with fits.open(saxo.current_path) as hdul:
            sent = hdul[0].data
        np.testing.assert_allclose(sent[0], 0.3, rtol=1e-6)
        np.testing.assert_allclose(saxo.model.slopes(applied.command_rad), sent, atol=1e-6)


def test_slope_limit_refuses(tmp_path: Path) -> None:
    with SaxoActuator(
        sink="file",
        sink_dir=tmp_path,
        pixel_scale_arcsec_per_px=PIXEL_SCALE,
        max_slope_px=0.3,
        stroke_rad=100.0,
        limit_policy="refuse",
    ) as saxo:
        before = saxo.current
        with pytest.raises(CommandRejected, match="max_slope_px"):
            saxo.apply(tilt_command(0.5, saxo.model), 7)
        assert saxo.current is before
        with fits.open(saxo.current_path) as hdul:
            assert hdul[0].header["CMD_ID"] == -1  # still the flat


def test_reference_slope_fits_file(tmp_path: Path) -> None:
    with SaxoActuator(
        sink="file", sink_dir=tmp_path, pixel_scale_arcsec_per_px=PIXEL_SCALE
    ) as saxo:
        command = tilt_command(0.1, saxo.model)
        applied = saxo.apply(command, 11)
        with fits.open(saxo.current_path) as hdul:
            data = hdul[0].data
            header = hdul[0].header
            mask = hdul["VALIDMSK"].data
        assert data.shape == (2, saxo.model.n_valid) and data.dtype == np.dtype(">f4")
        np.testing.assert_allclose(data, saxo.model.slopes(command), rtol=1e-6)
        assert header["CMD_ID"] == 11 and header["NVALID"] == saxo.model.n_valid
        assert header["BUNIT"] == "pix" and header["MASKSHA"] == saxo.model.mask_sha256
        np.testing.assert_array_equal(mask.astype(bool), saxo.model.valid_mask)
        np.testing.assert_allclose(applied.command_rad, saxo.model.reconstruct(data), atol=1e-12)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["saxo_refslopes.fits"]


def test_valid_mask_file_is_used(tmp_path: Path) -> None:
    mask = np.zeros((40, 40), dtype=np.uint8)
    mask[5:35, 5:35] = 1
    np.save(tmp_path / "mask.npy", mask)
    saxo = SaxoActuator(
        sink="file",
        sink_dir=tmp_path / "out",
        pixel_scale_arcsec_per_px=PIXEL_SCALE,
        valid_mask_path=tmp_path / "mask.npy",
    )
    assert saxo.model.n_valid == 900


@pytest.fixture
def gateway():
    gateway = SaxoGateway()
    yield gateway
    gateway.close()


def test_gateway_wire_format(gateway: SaxoGateway) -> None:
    with SaxoActuator(
        sink="req", endpoint=gateway.endpoint, pixel_scale_arcsec_per_px=PIXEL_SCALE
    ) as saxo:
        command = tilt_command(0.15, saxo.model)
        applied = saxo.apply(command, 99)
        assert not applied.clipped
    assert len(gateway.received) == 2  # the flat on open, then the command
    header, slopes = gateway.received[1]
    assert header["v"] == 1 and header["command_id"] == 99
    assert header["n_valid"] == saxo.model.n_valid and header["n_subap"] == 40
    assert header["dtype"] == "<f4" and header["shape"] == [2, saxo.model.n_valid]
    assert header["units"] == "px" and header["mask_sha256"] == saxo.model.mask_sha256
    assert isinstance(header["timestamp_ns"], int)
    np.testing.assert_allclose(slopes, saxo.model.slopes(command), rtol=1e-6)
    np.testing.assert_array_equal(applied.command_rad, saxo.model.reconstruct(slopes))
    assert gateway.received[0][0]["command_id"] == -1
    np.testing.assert_array_equal(gateway.received[0][1], 0.0)


def test_gateway_refusal_is_a_rejected_command(gateway: SaxoGateway) -> None:
    with SaxoActuator(
        sink="req", endpoint=gateway.endpoint, pixel_scale_arcsec_per_px=PIXEL_SCALE
    ) as saxo:
        before = saxo.current
        gateway.reply = lambda header: {"ok": False, "error": "loop open"}
        with pytest.raises(CommandRejected, match="loop open"):
            saxo.apply(tilt_command(0.1, saxo.model), 5)
        assert saxo.current is before
        gateway.reply = lambda header: {"ok": True, "result": {"command_id": 12345}}
        with pytest.raises(ActuatorError, match="expected command_id 6"):
            saxo.apply(tilt_command(0.1, saxo.model), 6)
        assert saxo.current is before


def test_gateway_silence_times_out_and_the_socket_recovers(gateway: SaxoGateway) -> None:
    with SaxoActuator(
        sink="req",
        endpoint=gateway.endpoint,
        pixel_scale_arcsec_per_px=PIXEL_SCALE,
        request_timeout_s=0.2,
    ) as saxo:
        gateway.reply = lambda header: None
        with pytest.raises(ActuatorError, match="no reply"):
            saxo.apply(tilt_command(0.1, saxo.model), 1)
        gateway.reply = lambda header: {"ok": True, "result": {"command_id": header["command_id"]}}
        applied = saxo.apply(tilt_command(0.1, saxo.model), 2)  # a fresh REQ socket
        assert applied.command_id == 2


def test_push_sink_needs_a_connected_gateway() -> None:
    context = zmq.Context.instance()
    pull = context.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    port = pull.bind_to_random_port("tcp://127.0.0.1")
    endpoint = f"tcp://127.0.0.1:{port}"
    try:
        with SaxoActuator(
            sink="push",
            endpoint=endpoint,
            pixel_scale_arcsec_per_px=PIXEL_SCALE,
            request_timeout_s=2.0,
        ) as saxo:
            saxo.apply(tilt_command(0.1, saxo.model), 3)
            messages = [pull.recv_multipart() for _ in range(2)]
        assert [msgpack.unpackb(m[1])["command_id"] for m in messages] == [-1, 3]
    finally:
        pull.close(linger=0)
    # nobody listening: IMMEDIATE makes the send fail instead of queueing forever
    saxo = SaxoActuator(
        sink="push",
        endpoint=endpoint,
        pixel_scale_arcsec_per_px=PIXEL_SCALE,
        request_timeout_s=0.1,
    )
    with pytest.raises(ActuatorError, match="not connected"):
        saxo.open()
    assert not saxo.is_open


@pytest.mark.parametrize(
    "kwargs",
    [
        {"sink": "req"},
        {"sink": "req", "endpoint": "saxo-gw:5571"},
        {"sink": "file"},
        {"sink": "carrier-pigeon"},
    ],
)
def test_bad_sink_configuration_is_refused(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        SaxoActuator(pixel_scale_arcsec_per_px=PIXEL_SCALE, **kwargs)  # type: ignore[arg-type]


def test_apply_is_safe_from_two_threads(tmp_path: Path) -> None:
    with SaxoActuator(
        sink="file", sink_dir=tmp_path, pixel_scale_arcsec_per_px=PIXEL_SCALE
    ) as saxo:
        errors: list[BaseException] = []

        def worker(offset: int) -> None:
            try:
                for index in range(10):
                    saxo.apply(tilt_command(0.01 * index, saxo.model), offset + index)
                    saxo.flat(offset + 100 + index)
            except (ActuatorError, OSError, ValueError) as exc:  # surfaced below
                errors.append(exc)

        threads = [threading.Thread(target=worker, args=(k * 1000,)) for k in range(2)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        assert not errors
        with fits.open(saxo.current_path) as hdul:
            assert hdul[0].header["CMD_ID"] == saxo.current.command_id
