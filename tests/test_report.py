import json

from conftest import run_cli


def test_report_files_and_contents(nh_build, tmp_path):
    out = tmp_path / "rep"
    proc = run_cli("report", nh_build, "-o", out, "--steps", 60, "--json", check=True)
    r = json.loads(proc.stdout)
    for name in ("report.md", "report.json", "solve_time_series.png", "solve_time_histogram.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk["c_solve_ms"] == r["c_solve_ms"] and r["steps"] == 60
    for series in ("c_solve_ms", "python_solve_ms"):
        s = r[series]
        assert 0 < s["min"] <= s["median"] <= s["p95"] <= s["p99"] <= s["max"]
    assert r["iterations"]["c_total"] > 0 and r["iterations"]["equal_fraction"] >= 0.9
    assert r["deadline"]["ts_ms"] == 20.0
    assert r["sizes"]["libnhmpc_a_bytes"] == (nh_build / "libnhmpc.a").stat().st_size
    assert r["sizes"]["main_nhmpc"]["text"] > 10_000
    assert r["machine"]["cores"] >= 1 and "-Werror" in r["c_flags"]
    md = (out / "report.md").read_text()
    assert f"{r['c_solve_ms']['median']:.3f}" in md and "Python / C" in md
    if r["memory"]["available"]:
        assert r["memory"]["peak_heap_bytes"] > 0 and r["memory"]["peak_stack_bytes"] > 0
