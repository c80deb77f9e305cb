"""The layers point one way: import-linter's contracts (.importlinter) hold, and the checker can fail."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")


def _lint(config: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(LINT), "--config", str(config), "--no-cache"], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)


def test_every_contract_is_kept():
    r = _lint(ROOT / ".importlinter")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 broken" in r.stdout and "BROKEN" not in r.stdout


def test_a_broken_contract_is_reported(tmp_path):
    """The same checker on a rule the code breaks (the service imports the engine): it must say so."""
    cfg = tmp_path / "broken.ini"
    cfg.write_text("[importlinter]\nroot_packages =\n    clearance.server\n\n"
                   "[importlinter:contract:x]\nname = the service without the engine\ntype = forbidden\n"
                   "source_modules = clearance.server.service\nforbidden_modules = clearance.server.engine\n")
    r = _lint(cfg)
    assert r.returncode != 0 and "BROKEN" in r.stdout, r.stdout + r.stderr
