"""``[ff.gs]``: FF-GS's parameters in the configuration reach the engine, bad ones are refused."""

from dataclasses import asdict, fields
from pathlib import Path

import pytest

from ffloop.config import ConfigError, GSConfig, load_config
from ffloop.ff.configure import ff_engine
from ffloop.ff.ffgs import GSSettings
from ffloop.simulate import ClosedLoop

MITHIC = Path(__file__).resolve().parents[2] / "configs" / "mithic-sim.toml"


def test_a_toml_value_reaches_the_engine(tmp_path: Path) -> None:
    # mithic-sim.toml has an [ff] table: the second one would be a TOML error, so merge
    text = MITHIC.read_text().replace("[ff]\n", '[ff]\nalgorithm = "ff-gs"\n', 1)
    path = tmp_path / "ffgs.toml"
    path.write_text(text + "\n[ff.gs]\nn_gs_iterations = 3\nmax_misfit_ratio = 0.8\n", "utf-8")
    cfg = load_config(path)
    for engine in (ff_engine(cfg), ClosedLoop(cfg).engine):
        assert engine.gs.n_gs_iterations == 3 and engine.gs.max_misfit_ratio == 0.8
        assert engine.gs.amplitude_weight == GSSettings().amplitude_weight


@pytest.mark.parametrize(
    "override, key",
    [
        ("ff.gs.amplitude_weight=0", "ff.gs.amplitude_weight"),
        ("ff.gs.n_gs_iterations=51", "ff.gs.n_gs_iterations"),
        ("ff.gs.max_misfit_ratio=1.5", "ff.gs.max_misfit_ratio"),
        ("ff.gs.n_iterations=3", "ff.gs.n_iterations"),
    ],
)
def test_a_bad_value_fails_with_a_message_naming_the_key(override: str, key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(MITHIC, ['ff.algorithm="ff-gs"', override])


def test_the_section_has_the_engines_parameters_and_defaults() -> None:
    # the engine's GSSettings is the reference: a setting added there is offered here
    assert set(GSConfig.model_fields) == {f.name for f in fields(GSSettings)}
    assert GSConfig().model_dump() == asdict(GSSettings())
