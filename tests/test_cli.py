import subprocess
import sys

from mwmjax.cli import main


def test_help_and_version(capsys):
    assert main(["version"]) == 0
    assert "mwmjax" in capsys.readouterr().out
    r = subprocess.run([sys.executable, "-m", "mwmjax.cli", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "version" in r.stdout
