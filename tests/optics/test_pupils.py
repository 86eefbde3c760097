"""The VLT pupil: the same bits as its meshgrid definition, and a copy for every caller."""

from __future__ import annotations

import numpy as np

from ffloop.optics import pupils


def meshgrid_vlt_pupil(n_px: int, rotation_deg: float, supersample: int) -> np.ndarray:
    y, x = pupils.pupil_coordinates(n_px, supersample)
    r = np.hypot(x, y)
    mask = (r <= 0.5) & (r >= pupils.VLT_OBSCURATION_RATIO / 2)
    for leg in pupils.vlt_spider_legs(rotation_deg):
        mask &= ~((np.abs(leg.signed_distance(y, x)) <= leg.width_d / 2) & (leg.along(y, x) > 0))
    return pupils._downsample(mask.astype(float), supersample)


def test_the_vlt_pupil_is_its_meshgrid_definition_to_the_bit() -> None:
    for n_px, rotation_deg in ((40, 0.0), (41, 12.5), (96, -30.0)):
        np.testing.assert_array_equal(
            pupils.vlt_pupil(n_px, rotation_deg), meshgrid_vlt_pupil(n_px, rotation_deg, 4)
        )


def test_each_caller_gets_its_own_writable_copy() -> None:
    first = pupils.vlt_pupil(32)
    first[...] = 0.0
    second = pupils.vlt_pupil(32)
    assert second.flags.writeable and second.sum() > 0
    np.testing.assert_array_equal(second, meshgrid_vlt_pupil(32, 0.0, 4))
