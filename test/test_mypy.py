"""mypy over the package, with the settings in setup.cfg ([mypy])."""
from pathlib import Path

from mypy import api
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.linter
def test_mypy():
    config = str(ROOT / 'setup.cfg')
    stdout, stderr, rc = api.run(
        ['--config-file', config, '--no-error-summary', str(ROOT / 'grasp_perception')])
    errors = [line for line in stdout.splitlines() if ': error:' in line]
    assert rc == 0 and not errors, (
        f'Found {len(errors)} type errors (mypy exit {rc}):\n' + stdout + stderr)
