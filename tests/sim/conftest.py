"""Shared, expensive simulated-bench objects (built once per test session)."""

from __future__ import annotations

import pytest

from ffloop.drivers.sim.bench import OpticalBench
from ffloop.drivers.sim.benchspec import BenchSpec
from ffloop.drivers.sim.correctors import DmCorrector


@pytest.fixture(scope="session")
def dm_273() -> DmCorrector:
    """A perfect 41x41 DM on the 273-px bench grid, commanded at 48 px."""
    return DmCorrector(273, 48)


@pytest.fixture(scope="session")
def dtts_bench() -> OpticalBench:
    """Aberration-free DTTS bench at S/N 50 (VLT 240 px, DM, Hawaii, 3% band). Tests only
    expose it or read its images: it has no time-varying terms."""
    return OpticalBench.from_spec(BenchSpec.dtts(lwe_pv_nm=0.0, snr=50.0))


@pytest.fixture()
def mithic_bench() -> OpticalBench:
    """Aberration-free MITHIC bench (clear 273 px, SLM, CoolSnap binned to 3.3, 32 px)."""
    return OpticalBench.from_spec(BenchSpec.mithic(lwe_pv_nm=0.0))
