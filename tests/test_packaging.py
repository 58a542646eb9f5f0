"""The wheel carries its package data, and both console scripts are declared."""
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def test_wheel_ships_dbcs_example_config_and_vehicles(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp_path), str(REPO)], check=True)
    (wheel,) = tmp_path.glob("*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for required in ("estimator/dbc/vehicle.dbc", "estimator/dbc/estimator.dbc", "estimator/data/estimator.toml",
                     "firmware_sim/vehicles/default.toml", "firmware_sim/vehicles/heavy.toml"):
        assert required in names, f"{required} missing from {wheel.name}"


def test_console_scripts_are_installed_and_run():
    """Both scripts the README uses exist in the environment's bin and answer --help (not a copy of pyproject)."""
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert {"estimator", "firmware-sim"} <= set(scripts)
    for name in ("estimator", "firmware-sim"):
        script = Path(sys.executable).parent / name
        assert script.exists(), f"{script} not installed"
        result = subprocess.run([str(script), "--help"], capture_output=True, text=True, timeout=120)
        assert result.returncode == 0, result.stderr
        assert result.stdout.startswith("usage: "), result.stdout[:200]


def test_example_config_is_the_systemd_one_and_valid():
    from estimator import config

    example = REPO / "systemd" / "estimator.toml"
    assert example.resolve() == config.EXAMPLE_CONFIG
    assert config.load(example) == config.default()
