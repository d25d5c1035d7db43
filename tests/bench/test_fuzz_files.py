"""bench.fuzz_files: hostile files through the command and a served gateway (a short run of
the benchmark's 10,000 cases), and the valid files its faults start from."""

from bench.fuzz_files import run, seed_files
from stacklsh.io import read_cloud


def test_the_files_the_faults_start_from_are_read_whole(tmp_path):
    for name, (suffix, data) in seed_files(n_points=400).items():
        path = tmp_path / f"{name}{suffix}"
        path.write_bytes(data)
        assert read_cloud(path).points.shape == (400, 3), name


def test_hostile_files_get_a_clear_refusal_from_the_command_and_a_4xx_from_the_gateway(tmp_path):
    report = run(200, seed_value=7, keep=tmp_path / "failures", progress=False)
    assert report["failures"] == [], report["failures"][:5]
    assert report["cases"] == 200
    # the faults are real and the files they leave readable are read: both outcomes occur
    assert report["command"].get("refused", 0) > 50 and report["command"].get("labelled", 0) > 0
    assert report["http"].get("200", 0) > 0 and sum(n for status, n in report["http"].items() if status.startswith("4")) > 50
