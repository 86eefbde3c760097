"""SlmMapping (wrapping, quantisation, registration, LUT) and the SlmActuator sinks."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits

from ffloop.drivers._files import read_png
from ffloop.drivers.errors import MissingExtra
from ffloop.drivers.slm import SLM_DISPLAY_EXTRA_MESSAGE, SlmActuator, SlmMapping

N = 48
TWO_PI = 2 * math.pi
LEVELS = 213


def grid() -> tuple[np.ndarray, np.ndarray]:
    """Centred F&F coordinates (x = column, y = row)."""
    c = (N - 1) / 2
    yy, xx = np.mgrid[0:N, 0:N].astype(float)
    return xx - c, yy - c


def small_mapping(**kwargs: object) -> SlmMapping:
    """A small panel; no mid-range offset, so that grey levels read as the command's phase."""
    params: dict[str, object] = {
        "panel_shape": (200, 240),
        "pupil_diameter_px": 96.0,
        "phase_offset_rad": 0.0,
    }
    params.update(kwargs)
    return SlmMapping(**params)  # type: ignore[arg-type]


def centre_pixel(mapping: SlmMapping) -> tuple[int, int]:
    cx, cy = mapping.pupil_center_xy_px
    return round(cy), round(cx)


def realised_command(mapping: SlmMapping, grey: np.ndarray) -> np.ndarray:
    """Panel phase the grey image produces, minus the flat, wrapped to [0, 2pi)."""
    return np.mod(mapping.phase_of_grey(grey) - mapping.flat_rad, TWO_PI)


# ---------------------------------------------------------------------- quantisation
def test_reported_command_is_the_quantised_unwrapped_command() -> None:
    mapping = SlmMapping()
    x, y = grid()
    command = 0.31 * x - 0.17 * y + 0.004 * x * y  # spans ~25 rad: wraps many times
    pattern = mapping.map(command)
    expected = np.rint(command * LEVELS / TWO_PI) * TWO_PI / LEVELS
    np.testing.assert_allclose(pattern.applied_rad, expected, rtol=0, atol=1e-12)
    levels = pattern.applied_rad / (TWO_PI / LEVELS)
    np.testing.assert_allclose(levels, np.rint(levels), rtol=0, atol=1e-9)  # whole levels
    assert np.abs(pattern.applied_rad - command).max() <= math.pi / LEVELS + 1e-12
    assert np.ptp(pattern.applied_rad) > 20  # unwrapped, not folded into one wave
    assert pattern.grey.dtype == np.uint8 and pattern.grey.shape == (1024, 1272)
    assert pattern.grey.max() < LEVELS


def test_constant_phase_wraps_modulo_two_pi() -> None:
    mapping = small_mapping(grey_2pi=200)
    r, c = centre_pixel(mapping)
    greys = {}
    for phase in (0.5, 0.5 + TWO_PI, 0.5 - 2 * TWO_PI, -0.5, TWO_PI):
        grey = mapping.map(np.full((N, N), phase)).grey
        greys[phase] = int(grey[r, c])
    assert greys[0.5] == greys[0.5 + TWO_PI] == greys[0.5 - 2 * TWO_PI] == round(0.5 * 200 / TWO_PI)
    assert greys[-0.5] == 200 - round(0.5 * 200 / TWO_PI)
    assert greys[TWO_PI] == 0


def test_panel_realises_the_interpolated_command_within_half_a_level() -> None:
    rng = np.random.default_rng(4)
    flat_grey = rng.integers(0, LEVELS, (200, 240))
    mapping = small_mapping(flat_rad=flat_grey * TWO_PI / LEVELS)
    x, y = grid()
    command = 0.2 * x + 0.1 * y
    grey = mapping.map(command).grey
    realised = realised_command(mapping, grey)
    # the command continued onto the panel: x grows with panel columns, y with rows
    cx, cy = mapping.pupil_center_xy_px
    scale = mapping.pupil_diameter_px / N
    rows, cols = np.mgrid[0:200, 0:240]
    intended = np.mod(0.2 * (cols - cx) / scale + 0.1 * (rows - cy) / scale, TWO_PI)
    inside = np.hypot(cols - cx, rows - cy) < 0.45 * mapping.pupil_diameter_px
    error = np.abs((realised - intended + math.pi) % TWO_PI - math.pi)[inside]
    assert error.max() <= math.pi / LEVELS + 1e-9
    outside = np.hypot(cols - cx, rows - cy) > 0.75 * mapping.pupil_diameter_px
    np.testing.assert_array_equal(grey[outside], flat_grey[outside])  # flat only out there


def test_flat_is_held_in_whole_grey_levels() -> None:
    flat = np.full((200, 240), 0.013)  # less than half a level
    flat[:, :120] = 1.0
    mapping = small_mapping(flat_rad=flat)
    np.testing.assert_allclose(mapping.flat_rad[:, 200], 0.0)
    np.testing.assert_allclose(
        mapping.flat_rad[:, 0], round(1.0 * LEVELS / TWO_PI) * TWO_PI / LEVELS
    )
    grey = mapping.map(np.zeros((N, N))).grey
    assert set(np.unique(grey)) == {0, round(1.0 * LEVELS / TWO_PI)}


def test_the_default_offset_keeps_a_command_within_half_a_wave_from_wrapping() -> None:
    """Zero sits at mid-range: a ramp from -3 to +3 rad is one run of grey levels; with no
    offset it wraps where it crosses zero. Either way the panel makes the same command."""
    x, _ = grid()
    ramp = 3.0 * x / np.abs(x).max()
    centred, uncentred = small_mapping(phase_offset_rad=math.pi), small_mapping()
    r, c = centre_pixel(centred)
    for mapping, wraps in ((centred, 0), (uncentred, 1)):
        row = mapping.map(ramp).grey[r, c - 45 : c + 46].astype(int)
        assert (np.diff(row) < -LEVELS // 2).sum() == wraps
    np.testing.assert_array_equal(centred.quantise(ramp), uncentred.quantise(ramp))
    assert SlmMapping().phase_offset_rad == math.pi


# ---------------------------------------------------------------------- registration
def tip_slope_on_panel(mapping: SlmMapping) -> tuple[float, float]:
    """Unwrapped panel phase gradient (per panel pixel) of a pure +x tip, at the pupil centre."""
    x, _ = grid()
    grey = mapping.map(0.25 * x).grey
    phase = realised_command(mapping, grey)
    r, c = centre_pixel(mapping)
    along_x = np.unwrap(phase[r, c - 20 : c + 21])
    along_y = np.unwrap(phase[r - 20 : r + 21, c])
    return (along_x[-1] - along_x[0]) / 40.0, (along_y[-1] - along_y[0]) / 40.0


@pytest.mark.parametrize(
    ("kwargs", "direction"),
    [
        ({}, (1, 0)),
        ({"flip_x": True}, (-1, 0)),
        ({"flip_y": True}, (1, 0)),
        ({"rotation_deg": 90.0}, (0, 1)),
        ({"rotation_deg": -90.0}, (0, -1)),
        ({"rotation_deg": 180.0}, (-1, 0)),
        ({"rotation_deg": 90.0, "flip_x": True}, (0, -1)),
    ],
)
def test_a_pure_tip_maps_to_the_right_direction(
    kwargs: dict[str, object], direction: tuple[int, int]
) -> None:
    mapping = small_mapping(**kwargs)
    expected = 0.25 * N / mapping.pupil_diameter_px  # rad per panel pixel
    gx, gy = tip_slope_on_panel(mapping)
    assert gx == pytest.approx(direction[0] * expected, abs=0.02 * expected)
    assert gy == pytest.approx(direction[1] * expected, abs=0.02 * expected)


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"rotation_deg": 30.0},
        {"rotation_deg": -120.0, "flip_y": True},
        {"rotation_deg": 90.0, "flip_x": True},
        {"flip_x": True, "flip_y": True},
    ],
)
def test_an_off_centre_sample_lands_where_panel_xy_says(kwargs: dict[str, object]) -> None:
    mapping = small_mapping(**kwargs)
    command = np.zeros((N, N))
    command[10, 35] = 3.0  # one sample, away from both axes
    grey = mapping.map(command).grey
    row, col = np.unravel_index(np.argmax(grey), grey.shape)
    x, y = mapping.panel_xy(10, 35)
    assert abs(col - x) <= 1.0 and abs(row - y) <= 1.0


def test_rotation_by_an_angle_tilts_the_fringes() -> None:
    mapping = small_mapping(rotation_deg=30.0)
    gx, gy = tip_slope_on_panel(mapping)
    assert math.degrees(math.atan2(gy, gx)) == pytest.approx(30.0, abs=1.0)


def test_panel_coordinates_of_samples() -> None:
    mapping = SlmMapping(pupil_center_xy_px=(700.0, 400.0))
    scale = 273.0 / N
    x, y = mapping.panel_xy(0, N - 1)  # top-right sample
    assert (x, y) == pytest.approx((700.0 + 23.5 * scale, 400.0 - 23.5 * scale))
    flipped = SlmMapping(pupil_center_xy_px=(700.0, 400.0), flip_y=True, rotation_deg=90.0)
    x, y = flipped.panel_xy(0, N - 1)
    # v -> -v then rotate: (u, v) = (23.5 s, 23.5 s) -> (-23.5 s, 23.5 s)
    assert (x, y) == pytest.approx((700.0 - 23.5 * scale, 400.0 + 23.5 * scale))


def test_the_pupil_lands_at_its_centre() -> None:
    mapping = SlmMapping(pupil_center_xy_px=(400.0, 600.0), phase_offset_rad=0.0)
    command = np.zeros((N, N))
    command[N // 2 - 1 : N // 2 + 1, N // 2 - 1 : N // 2 + 1] = 1.0  # bump at the centre
    grey = mapping.map(command).grey
    rows, cols = np.nonzero(grey)
    assert rows.mean() == pytest.approx(600.0, abs=1.0)
    assert cols.mean() == pytest.approx(400.0, abs=1.0)


def test_cubic_interpolation_is_available() -> None:
    x, y = grid()
    command = 3.0 * np.sin(0.3 * x) * np.cos(0.2 * y)
    linear = small_mapping(order=1).map(command).grey
    cubic = small_mapping(order=3).map(command).grey
    assert cubic.shape == linear.shape
    assert 0 < np.count_nonzero(cubic != linear) < 0.2 * cubic.size


# ---------------------------------------------------------------------- LUT calibration
def test_linear_lut_matches_grey_2pi() -> None:
    x, y = grid()
    command = 0.3 * x + 0.05 * y + 0.001
    linear = small_mapping(grey_2pi=LEVELS).map(command)
    lut = np.arange(256) * TWO_PI / LEVELS
    looked_up = small_mapping(lut_rad=lut).map(command)
    np.testing.assert_array_equal(looked_up.grey, linear.grey)
    np.testing.assert_allclose(looked_up.applied_rad, linear.applied_rad, atol=1e-12)


def test_nonlinear_lut_picks_the_nearest_phase_and_reports_it() -> None:
    lut = TWO_PI * 1.1 * (np.arange(256) / 255.0) ** 1.4  # gamma-like response, > 2 pi
    rng = np.random.default_rng(2)
    flat = rng.uniform(0, TWO_PI, (200, 240))
    mapping = small_mapping(lut_rad=lut, flat_rad=flat)
    x, y = grid()
    command = 0.2 * x - 0.1 * y
    pattern = mapping.map(command)
    reached = lut - lut[0]
    usable = reached < TWO_PI
    steps = np.diff(reached[usable])
    # every panel pixel shows the usable level nearest (circularly) to command + flat
    grey = pattern.grey
    assert grey.max() <= np.flatnonzero(usable).max()
    # the reported command is within half the coarsest step of the command, and consistent
    error = np.abs(pattern.applied_rad - command)
    assert error.max() <= max(steps.max(), TWO_PI - reached[usable].max()) / 2 + 1e-9
    assert np.abs(pattern.applied_rad - mapping.quantise(command)).max() == 0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"pupil_diameter_px": 300.0, "panel_shape": (200, 240)},
        {"pupil_center_xy_px": (10.0, 100.0), "panel_shape": (200, 240), "pupil_diameter_px": 96.0},
        {"grey_2pi": 300},
        {"grey_2pi": 1},
        {"lut_rad": np.zeros(256)},
        {"lut_rad": np.arange(255.0)},
        {"order": 2},
        {"flat_rad": np.zeros((10, 10))},
    ],
)
def test_bad_mappings_are_refused(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        SlmMapping(**kwargs)  # type: ignore[arg-type]


def test_map_refuses_bad_commands() -> None:
    mapping = small_mapping()
    with pytest.raises(ValueError):
        mapping.map(np.zeros((N, N + 1)))
    bad = np.zeros((N, N))
    bad[0, 0] = np.nan
    with pytest.raises(ValueError):
        mapping.map(bad)


def test_map_fills_a_given_panel_buffer() -> None:
    mapping = small_mapping()
    buffer = np.empty((200, 240), dtype=np.uint8)
    pattern = mapping.map(np.ones((N, N)), grey_out=buffer)
    assert pattern.grey is buffer
    with pytest.raises(ValueError):
        mapping.map(np.ones((N, N)), grey_out=np.empty((200, 240), dtype=np.uint16))


# ---------------------------------------------------------------------- actuator sinks
@pytest.mark.parametrize("file_format", ["png", "npy", "fits"])
def test_file_sink_writes_the_grey_image_atomically(tmp_path: Path, file_format: str) -> None:
    sink = tmp_path / "sink"
    with SlmActuator(sink="file", sink_dir=sink, file_format=file_format, stroke_rad=10.0) as slm:
        x, _ = grid()
        slm.apply(0.2 * x, 42)
        path = slm.current_path
        assert path == sink / f"slm.{file_format}"
        if file_format == "png":
            image, text = read_png(path)
            assert text["ffloop.command_id"] == "42"
        elif file_format == "npy":
            image = np.load(path)
        else:
            with fits.open(path) as hdul:
                image = hdul[0].data
                assert hdul[0].header["CMD_ID"] == 42
        np.testing.assert_array_equal(image, slm.grey_image)
        assert image.dtype == np.uint8
    assert sorted(p.name for p in sink.iterdir()) == [f"slm.{file_format}"]  # no temporaries


def test_flat_and_lut_files_are_loaded(tmp_path: Path) -> None:
    flat_grey = np.zeros((1024, 1272))
    flat_grey[:, :600] = 50
    np.save(tmp_path / "flat.npy", flat_grey)
    np.savetxt(tmp_path / "lut.txt", np.arange(256) * TWO_PI / LEVELS)
    with SlmActuator(
        sink="file",
        sink_dir=tmp_path / "out",
        flat_path=tmp_path / "flat.npy",
        flat_units="grey",
        lut_path=tmp_path / "lut.txt",
        phase_offset_rad=0.0,  # the flat's own levels
    ) as slm:
        assert set(np.unique(slm.grey_image)) == {0, 50}
        assert slm.mapping.lut_rad is not None


def test_display_sink_without_pygame_names_the_extra(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "pygame", None)  # import pygame -> ImportError
    slm = SlmActuator(sink="display")
    with pytest.raises(MissingExtra) as info:
        slm.open()
    assert str(info.value) == SLM_DISPLAY_EXTRA_MESSAGE
    assert "pip install 'ffloop[slm-display]'" in str(info.value)
    assert not slm.is_open


def test_display_sink_with_pygame(monkeypatch: pytest.MonkeyPatch) -> None:
    pygame = pytest.importorskip("pygame", reason="pygame (extra 'slm-display') is not installed")
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    pygame.display.init()
    width, height = pygame.display.get_desktop_sizes()[0]
    pygame.display.quit()
    slm = SlmActuator(
        sink="display",
        display_index=0,
        panel_shape=(height, width),
        pupil_diameter_px=min(width, height) * 0.8,
    )
    with slm:
        x, _ = grid()
        slm.apply(0.3 * x, 1)
        shown = pygame.surfarray.array2d(slm._surface).T  # what was blitted, [row, col]
        np.testing.assert_array_equal(shown, slm.grey_image)
    with pytest.raises(Exception, match="1 display"):
        SlmActuator(sink="display", display_index=1, panel_shape=(height, width)).open()
