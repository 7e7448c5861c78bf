import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import pytest  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def _warm_jit_cache():
    """Compile the numba filter and observer kernels once, in this process, before any test starts `insgps`
    subprocesses: they then load the cached machine code (about 1 s) instead of each compiling it
    (about 40 s cold, and several at once on 2 cores)."""
    from insgps_cli.estimators.ekf import use_jit

    if not use_jit():
        return
    import dataclasses

    from insgps_cli import config
    from insgps_cli.estimators import get
    from insgps_cli.estimators.init import initial_state
    from insgps_cli.sim import gnss, sensors
    from insgps_cli.sim.generate import generate, physical_tuning
    from insgps_cli.sim.trajectory import scenario

    log = generate(scenario("circle", duration=3.0), imu_rate=50, imu_spec=sensors.get_preset("tactical"),
                   preset_name="tactical", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                   mag_spec=None, seed=0)
    cfg = config.to_si(config.resolve(None, {}, None, physical_tuning(log.meta, log.imu))[0])
    init = initial_state(log, cfg, "truth")
    for name in ("ekf-closed", "ekf-open", "ins", "ekf-rts"):
        get(name)(log, cfg, init, name)
    # and the observer's kernel (it needs a magnetometer)
    log = generate(scenario("circle", duration=3.0), imu_rate=50, imu_spec=sensors.get_preset("tactical"),
                   preset_name="tactical", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                   mag_spec=dataclasses.replace(gnss.get_mag_preset("thesis"), rate=50.0), seed=0)
    get("ogg")(log, cfg, initial_state(log, cfg, "truth"), "ogg")
