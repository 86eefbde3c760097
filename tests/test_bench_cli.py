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
