"""slicer.layerpool: layers worked out by spawned worker processes, and the pool always let go."""

import subprocess
import sys

# Workers that spend their time writing large results into the pool's result pipe: work abandoned
# after the first layer kills them, most likely in the middle of writing one.
_ABANDON = '''
import sys
from slicer import layerpool


class Big:
    def layer(self, i):
        return str(i) * (16 << 20)


if __name__ == "__main__":
    it = layerpool.map_layers(Big(), ((i,) for i in range(6, 60)), 2)
    assert next(it)[:1] == "6"
    it.close()                      # abandoned: the workers are killed
    print("stopped", flush=True)
'''


def test_abandoned_work_lets_the_process_exit(tmp_path):
    """A worker killed while it writes a result must not leave the interpreter waiting at exit for
    the pool's manager thread (which would wait for the rest of that result for ever)."""
    script = tmp_path / "abandon.py"
    script.write_text(_ABANDON)
    for _ in range(3):
        run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
        assert run.returncode == 0 and run.stdout.strip() == "stopped", run.stderr
