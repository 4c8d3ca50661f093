"""The installed distribution: scenarios inside it, libsumo and pyarrow side by side."""

import subprocess
import sys

from driverstyle.scenario import available_scenarios, scenario_root


def test_scenarios_ship_inside_the_package():
    assert "car_following" in available_scenarios()
    folder = scenario_root() / "car_following"
    for name in ("scenario.toml", "highway.net.xml", "car_following.sumocfg", "highway.nod.xml", "highway.edg.xml"):
        assert (folder / name).is_file(), name


def test_libsumo_and_pyarrow_load_in_one_process_without_an_arrow_warning():
    code = "import pyarrow, libsumo, pandas; pandas.DataFrame({'a': [1]}).to_parquet('/dev/null'); print(pyarrow.__version__)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "incompatible" not in done.stdout + done.stderr
