"""robot_seed draws a whole robot: deterministic, different per seed, inside the documented
population ranges, and absent by default (the one robot every other result uses)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pourfeel.cli import app
from pourfeel.config import flatten
from pourfeel.errors import ConfigError
from pourfeel.sim import population as pop
from pourfeel.sim.world import WorldConfig, load_world

DOC = Path(__file__).resolve().parents[2] / "docs" / "population.md"


def _get(cfg, key):
    for part in key.split("."):
        cfg = getattr(cfg, part)
    return cfg


def test_the_default_world_is_not_a_drawn_robot():
    w = WorldConfig()
    assert w.robot_seed == pop.NO_ROBOT
    assert load_world(None) == w
    assert (w.truth_seed, w.torque_sensors.unit_seed, w.biotac.unit_seed) == (7, 7, 11)


def test_a_robot_is_deterministic_per_seed_and_differs_between_seeds():
    a, b, c = pop.draw_robot(None, 5), pop.draw_robot(WorldConfig(), 5), pop.draw_robot(None, 6)
    assert a == b and a.robot_seed == 5
    assert a != c
    va, vc = pop.robot_values(a), pop.robot_values(c)
    # every drawn seed and magnitude moves between two robots, and away from the default robot
    default = pop.robot_values(dataclasses.replace(WorldConfig(), robot_seed=5))
    for key in (*pop.SEEDS, *(r.key for r in pop.POPULATION)):
        assert va[key] != vc[key], key
        assert va[key] != default[key], key


@pytest.mark.parametrize("seed", [0, 1, 2, 17, 2**31 - 1])
def test_drawn_values_stay_in_the_population_ranges_and_the_valid_ranges(seed):
    w = pop.draw_robot(None, seed)
    bounds = pop.population_bounds()
    for r in pop.POPULATION:
        v, (lo, hi) = _get(w, r.key), bounds[r.key]
        vs, los, his = (v, lo, hi) if isinstance(v, tuple) else ((v,), (lo,), (hi,))
        for x, a, b in zip(vs, los, his, strict=True):
            assert a * (1 - 1e-12) <= x <= b * (1 + 1e-12), (r.key, x, a, b)
    WorldConfig(**{f.name: getattr(w, f.name) for f in dataclasses.fields(w)})  # validates every field
    # the parts nobody draws are the default robot's
    assert w.cell == WorldConfig().cell and w.liquid == WorldConfig().liquid
    assert w.torque_sensors.gear_ratio == WorldConfig().torque_sensors.gear_ratio


def test_population_ranges_sit_inside_the_validation_ranges():
    base = WorldConfig()
    for key, (lo, hi) in pop.population_bounds().items():
        parent, _, name = key.rpartition(".")
        f = next(f for f in dataclasses.fields(_get(base, parent)) if f.name == name)
        vlo, vhi = f.metadata["lo"], f.metadata["hi"]
        for x in (lo if isinstance(lo, tuple) else (lo,)) + (hi if isinstance(hi, tuple) else (hi,)):
            assert (vlo is None or x >= vlo) and (vhi is None or x <= vhi), key
        assert all(r.source for r in pop.POPULATION)


def test_bad_robot_seeds_are_refused():
    for bad in (-1, 2**31, 1.5, True):
        with pytest.raises(ConfigError, match="robot_seed"):
            pop.draw_robot(None, bad)


def test_a_world_file_draws_the_robot_and_its_own_keys_win(tmp_path):
    p = tmp_path / "w.toml"
    p.write_text("robot_seed = 3\n[torque_sensors]\nnoise_std_nm = [0.5, 0.25]\n")
    w = load_world(str(p))
    drawn = pop.draw_robot(None, 3)
    assert w.torque_sensors.noise_std_nm == (0.5, 0.25)
    assert w.truth_seed == drawn.truth_seed and w.biotac == drawn.biotac
    assert w.torque_sensors.gain_error_std == drawn.torque_sensors.gain_error_std
    assert dataclasses.replace(w, torque_sensors=drawn.torque_sensors) == drawn
    # world info shows the drawn robot
    res = CliRunner().invoke(app, ["world", "info", "--world", str(p), "--json"])
    assert res.exit_code == 0, res.output
    import json

    info = json.loads(res.output)
    assert info["robot_seed"] == 3 and info["truth_seed"] == drawn.truth_seed


def test_a_world_file_with_a_robot_seed_out_of_range_is_one_line(tmp_path):
    p = tmp_path / "w.toml"
    p.write_text("robot_seed = -2\n")
    with pytest.raises(ConfigError, match="robot_seed"):
        load_world(str(p))


def test_noise_scale_and_grasp_tolerance():
    w = pop.draw_robot(None, 1)
    s = pop.scale_torque_noise(w, 4.0)
    for key in pop.NOISE_KEYS:
        assert _get(s, key) == pytest.approx(tuple(4.0 * x for x in _get(w, key)))
    assert s.torque_sensors.gain_error_std == w.torque_sensors.gain_error_std  # repeatable errors stay
    assert s.torque_sensors.friction_coulomb_nm == w.torque_sensors.friction_coulomb_nm
    assert pop.with_grasp_tolerance(w, 3.0).robot.grasp_perturbation_m == pytest.approx(0.003)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ConfigError):
            pop.scale_torque_noise(w, bad)
    with pytest.raises(ConfigError, match="out of range"):
        pop.scale_torque_noise(w, 1e3)  # beyond the noise's valid range
    with pytest.raises(ConfigError, match="grasp tolerance"):
        pop.with_grasp_tolerance(w, 6.0)


def test_the_default_robot_keeps_its_dataset_identity(monkeypatch):
    # a default-world dataset collected before robot_seed existed still resumes
    from pourfeel.data import collect as c

    seen = {}
    monkeypatch.setattr(c, "run_campaign", lambda out_dir, params, fn, **kw: seen.update(kw["world_config_json"]))
    c.collect("/nonexistent", None, WorldConfig())
    assert seen == {k: v for k, v in flatten(WorldConfig()).items() if k != "robot_seed"}
    seen.clear()
    c.collect("/nonexistent", None, pop.draw_robot(None, 2))
    assert seen["robot_seed"] == 2


def test_committed_population_doc_is_up_to_date():
    assert DOC.read_text() == pop.render_population_md(), "run: python scripts/gen_param_docs.py"
    for r in pop.POPULATION:
        assert f"`{r.key}`" in DOC.read_text()
