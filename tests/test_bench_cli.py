"""``ffloop bench``: runs the benchmark scripts of the source tree."""

from __future__ import annotations

import pytest

from ffloop.cli import main


def test_bench_passes_its_options_to_the_script(capfd: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "end-to-end", "--help"]) == 0
    out = capfd.readouterr().out
    assert "--layout" in out and "--memory-minutes" in out


def test_bench_refuses_an_unknown_benchmark(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["bench", "nonsense"])
    assert "invalid choice" in capsys.readouterr().err


def test_the_bare_ipc_hop_measures_every_message() -> None:
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    try:
        from _ipc_hop import one_way_us
    finally:
        sys.path.pop(0)
    for transport in ("zmq", "lane"):
        hop = one_way_us(1024, 0.001, n=20, transport=transport)
        assert hop["n"] == 20
        assert 0 < hop["median"] <= hop["p90"] < 1e6  # microseconds, on one host's clock
