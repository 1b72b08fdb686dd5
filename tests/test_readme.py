"""The README is the user's manual: its commands, frame table and cansend payloads must be true."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from holocart.bus.codec import protocol

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", README, flags=re.S)


def test_quick_start_is_two_commands_and_ci_runs_the_test_one():
    quick = _blocks("sh")[0].strip().splitlines()
    assert quick == ["pip install -e . && holocart run configs/mecanum4.yaml", "bash tests/run.sh"]
    ci = [l for l in (ROOT / ".ci" / "run").read_text().splitlines() if l and not l.startswith(("#", "set ", "cd "))]
    assert ci == [quick[1]]


def test_the_frame_table_in_the_readme_is_what_holocart_dbc_prints():
    out = subprocess.run([sys.executable, "-m", "holocart.sim.cli.main", "dbc"], capture_output=True, text=True,
                         cwd=ROOT, timeout=120).stdout
    printed = {l.rstrip() for l in out.splitlines()}
    block = next(b for b in _blocks("text") if "TwistCommand" in b and "0x000" in b)
    lines = [l.rstrip() for l in block.splitlines() if l.strip()]
    assert len(lines) > 20
    missing = [l for l in lines if l not in printed]
    assert not missing, f"README lines not in `holocart dbc`: {missing}"


CANSEND = re.compile(r"cansend vcan0 ([0-9A-Fa-f]{3})#([0-9A-Fa-f]*)\s+# (.*)")


def test_the_cansend_examples_decode_to_what_their_comments_say():
    p = protocol()
    examples = CANSEND.findall(README)
    assert len(examples) >= 5
    for fid, data, comment in examples:
        codec = p.by_id(int(fid, 16))
        assert codec is not None, fid
        values = codec.decode(bytes.fromhex(data))
        assert len(bytes.fromhex(data)) == codec.length
        if codec.name == "TwistCommand":
            for axis in ("vx", "vy"):
                m = re.search(rf"{axis} = ([0-9.]+) m/s", comment)
                assert values[axis] == pytest.approx(float(m.group(1)) if m else 0.0), comment
        elif codec.name == "ControllerCommand":
            name = p.choices("ControllerCommand", "command")[values["command"]]
            assert name in comment
        else:
            assert codec.name in comment
