"""The on-disk cache of the simulated bench's operators."""

from __future__ import annotations

import numpy as np
import pytest

from ffloop.drivers.sim import opcache


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("FFLOOP_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def counting_build(calls: list[int]):
    def build() -> dict[str, np.ndarray]:
        calls.append(1)
        return {"a": np.arange(6.0).reshape(2, 3), "n": np.array(4)}

    return build


def test_the_second_request_is_served_from_disk(cache) -> None:
    calls: list[int] = []
    first = opcache.load_or_build("op", b"key", counting_build(calls))
    second = opcache.load_or_build("op", b"key", counting_build(calls))
    assert calls == [1]
    np.testing.assert_array_equal(second["a"], first["a"])
    assert int(second["n"]) == 4 and not second["a"].flags.writeable
    assert type(second["a"]) is np.ndarray  # over the file's mapping, not an np.memmap
    assert len(list(cache.glob("sim-op-*"))) == 1
    opcache.load_or_build("op", b"other key", counting_build(calls))
    assert calls == [1, 1]


def test_a_corrupt_file_is_rebuilt_and_an_unusable_cache_only_costs_the_build(
    cache, tmp_path, monkeypatch
) -> None:
    calls: list[int] = []
    opcache.load_or_build("op", b"key", counting_build(calls))
    (path,) = cache.glob("sim-op-*")
    (path / "a.npy").write_bytes(b"not an npy file")
    again = opcache.load_or_build("op", b"key", counting_build(calls))
    assert calls == [1, 1] and again["a"].shape == (2, 3)
    stored = (path / "a.npy").read_bytes()
    (path / "a.npy").write_bytes(stored[:-8])  # truncated: the mapping would overrun it
    assert opcache.load_or_build("op", b"key", counting_build(calls))["a"].shape == (2, 3)
    assert calls == [1, 1, 1]
    reloaded = opcache.load_or_build("op", b"key", counting_build(calls))
    assert calls == [1, 1, 1]  # the rebuilt entry replaced the broken one
    np.testing.assert_array_equal(reloaded["a"], again["a"])
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    monkeypatch.setenv("FFLOOP_CACHE", str(not_a_dir))
    assert opcache.load_or_build("op", b"key", counting_build(calls))["a"].shape == (2, 3)
    assert calls == [1, 1, 1, 1]


def test_operators_loaded_from_disk_give_the_same_dm_and_saxo(cache) -> None:
    from ffloop.drivers.sim.actuators import SimSaxoActuator
    from ffloop.drivers.sim.ao_loop import ao_loop
    from ffloop.drivers.sim.bench import OpticalBench
    from ffloop.drivers.sim.benchspec import BenchSpec
    from ffloop.drivers.sim.correctors import _fit_inverse

    def saxo() -> SimSaxoActuator:
        spec = BenchSpec.dtts(lwe_pv_nm=0.0, ff_pupil_px=24, pupil_px=96)
        return SimSaxoActuator(bench=OpticalBench.from_spec(spec), n_pupil=24, n_subap=20)

    _fit_inverse.cache_clear()
    ao_loop.cache_clear()
    built = saxo()
    # SAXO's loop; the DM fit inverse only once something fits (SAXO sets the actuators)
    assert len(list(cache.glob("sim-*"))) == 1
    assert built.bench.corrector._reconstructor.ndim == 2
    assert len(list(cache.glob("sim-*"))) == 2
    _fit_inverse.cache_clear()
    ao_loop.cache_clear()
    loaded = saxo()
    assert loaded.loop is not built.loop
    np.testing.assert_array_equal(loaded.loop.command_matrix, built.loop.command_matrix)
    np.testing.assert_array_equal(loaded.loop.factor[0], built.loop.factor[0])
    np.testing.assert_array_equal(
        loaded.bench.corrector._reconstructor, built.bench.corrector._reconstructor
    )
    command = np.random.default_rng(1).standard_normal((24, 24))
    with built, loaded:
        np.testing.assert_array_equal(
            loaded.apply(command, 1).command_rad, built.apply(command, 1).command_rad
        )
