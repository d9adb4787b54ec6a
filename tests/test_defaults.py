"""One source for every default: the dataclasses, the parameter declarations, the built-in
scenario and the README's scenario reference agree."""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import MISSING, fields
from pathlib import Path

import pytest

from controller.gains import Gains
from controller.tde import INERTIA_FRACTIONS, ControllerParams
from drivers.devices import FaultSpec
from drivers.driver import DriverConfig
from drivers.jitter import JitterConfig
from drivers.limits import ThrusterLimits
from hil.params.declarations import (
    DECLARATIONS,
    controller_table,
    devices_table,
    driver_table,
    plant_table,
)
from hil.scenario.actuation import device_config, driver_config
from hil.scenario.loader import DEFAULTS, load_scenario
from hil.scenario.rig import RigConfig
from plant.sensors import SensorConfig

ROOT = Path(__file__).resolve().parents[1]


def _default(cls, name):
    f = {f.name: f for f in fields(cls)}[name]
    return f.default_factory() if f.default is MISSING else f.default


@pytest.fixture(scope="module")
def builtin():
    """The built-in scenario: defaults only (the figure8 reference is the default one)."""
    return load_scenario({})


def test_controller_defaults_are_the_dataclass_defaults(builtin):
    cp = builtin.controller
    for name in ("window", "beta_u", "beta_q", "beta_r", "period", "k_delta_s", "k_delta_r",
                 "attitude", "anti_windup", "hold_steps"):
        assert getattr(cp, name) == _default(ControllerParams, name), name
        assert DEFAULTS["controller"][name] == _default(ControllerParams, name), name
    assert cp.gains == Gains()
    true = builtin.vehicle.command_inertia(builtin.reference.speed)
    for ax, frac in INERTIA_FRACTIONS.items():
        assert getattr(cp, f"m_{ax}") == pytest.approx(frac * true[f"m_{ax}"], rel=1e-12)
    assert cp.thruster.sign == ThrusterLimits().sign
    assert cp.thruster.reverse_dwell == ThrusterLimits().reverse_dwell


def test_rig_defaults_are_the_rig_config_defaults(builtin):
    assert builtin.rig == RigConfig()
    assert DEFAULTS["rig"] == {f.name: _default(RigConfig, f.name) for f in fields(RigConfig)}
    cfg, jit = driver_config(builtin)
    assert jit is None and cfg.watchdog_timeout == DriverConfig(
        thruster=cfg.thruster, fins=cfg.fins).watchdog_timeout


def test_every_declared_default_is_what_the_builtin_scenario_flies(builtin):
    """For every live parameter with a default: the node's table built from the resolved
    built-in scenario holds exactly the declared default."""
    cfg, _ = driver_config(builtin)
    tables = {"controller": controller_table(builtin.controller), "plant": plant_table(builtin),
              "driver": driver_table(cfg, JitterConfig()),
              "devices": devices_table(device_config(builtin))}
    checked = 0
    for node, specs in DECLARATIONS.items():
        values = tables[node].values
        for s in specs:
            if s.default is None:  # "the vehicle's" / "a fraction of the true inertia"
                continue
            v = values[s.name]
            assert v == s.default or (isinstance(v, float) and math.isclose(v, s.default)), \
                (node, s.name, v, s.default)
            checked += 1
    assert checked > 60


def test_declared_defaults_come_from_the_dataclasses():
    spec = {(n, s.name): s.default for n, specs in DECLARATIONS.items() for s in specs}
    for k, v in Gains().as_dict().items():
        assert spec["controller", k] == v
    for f in fields(SensorConfig):
        if ("plant", f.name) in spec:
            assert spec["plant", f.name] == _default(SensorConfig, f.name)
    for k in ("delay", "low", "high", "mean", "std", "median", "sigma", "drop_prob",
              "ge_p_good_to_bad", "ge_p_bad_to_good", "ge_drop_bad", "distribution"):
        assert spec["driver", f"jitter.{k}"] == _default(JitterConfig, k)
    for k in ("mode", "delay", "corrupt", "prob", "silent"):
        name = "fault" if k == "mode" else k
        assert spec["devices", f"fin2.{name}"] == _default(FaultSpec, k)
    assert spec["devices", "esc.ramp"] == FaultSpec().ramp
    assert spec["driver", "watchdog_timeout"] == _default(DriverConfig, "watchdog_timeout")


def _readme_scenario_reference() -> dict:
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```toml\n(.*?)```", text, flags=re.S)
    ref = [b for b in blocks if b.startswith("[run]") and "[controller]" in b]
    assert len(ref) == 1, "the README has one full scenario reference"
    return tomllib.loads(ref[0])


def test_readme_scenario_reference_is_the_default_scenario_written_out():
    """Every value the README's scenario reference shows is what ``figure8`` resolves to
    (the defaults, the figure8 file, and the vehicle file's limits), except its example
    schedule."""
    doc = _readme_scenario_reference()
    scn = load_scenario("figure8")
    raw = scn.raw
    act = scn.vehicle.act
    resolved_from_vehicle = {
        ("limits", "n_max"): scn.controller.thruster.n_max,
        ("limits", "ndot_max"): scn.controller.thruster.ndot_max,
        ("limits", "fin_max_deg"): math.degrees(scn.controller.fins.delta_max),
        ("limits", "fin_rate_deg"): math.degrees(scn.controller.fins.rate_max),
        ("actuators", "thruster_tau"): act["thruster_tau"],
        ("actuators", "fin_tau"): act["fin_tau"],
        ("actuators", "fin_rate_deg"): act["fin_rate_deg"],
    }
    checked = 0
    for section, table in doc.items():
        if section == "schedule":
            continue
        for key, value in table.items():
            if isinstance(value, dict):  # [controller.gains]
                for g, gv in value.items():
                    assert getattr(scn.controller.gains, g) == gv, (section, key, g)
                    checked += 1
                continue
            if section == "sensors":  # a free table: SensorConfig fills in its defaults
                want = getattr(scn.sensors, key)
            else:
                want = resolved_from_vehicle.get((section, key), raw[section][key])
            assert value == pytest.approx(want) if isinstance(value, float) else value == want, \
                (section, key, value, want)
            checked += 1
    assert checked > 40
