"""An installed wheel (not the checkout) carries templates/, c_runtime/ and the shipped
networks, and can build a controller on its own."""

import json
import os
import subprocess
import sys

from conftest import REPO


def test_wheel_builds_a_controller(tmp_path):
    dist, site = tmp_path / "dist", tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(dist), str(REPO)],
                   check=True, capture_output=True)
    wheel = next(dist.glob("nhcodegen-*.whl"))
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)],
                   check=True, capture_output=True)
    env = {**os.environ, "PYTHONPATH": str(site)}
    code = ("import json, nhcodegen, nhcodegen.codegen as c, nhcodegen.models as m; "
            "print(json.dumps([nhcodegen.__file__, str(c.templates_dir()), str(c.runtime_dir())]))")
    where = json.loads(subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True, check=True).stdout)
    assert all(p.startswith(str(site)) for p in where), where
    out = tmp_path / "nh"
    proc = subprocess.run([sys.executable, "-m", "nhcodegen.cli", "build", "--horizon", "8", "--tail", "22", "-o", str(out), "--json"],
                          env=env, cwd=tmp_path, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert (out / "libnhmpc.a").is_file() and json.loads(proc.stdout)["skipped"] is False
