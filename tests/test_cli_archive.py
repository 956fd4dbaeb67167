"""`pdiff archive info|convert`: real output, one-line errors, nothing overwritten."""

import json
import subprocess
import sys

import numpy as np

from lightning_pdiff.archive import load_archive
from lightning_pdiff.cli.main import main


def test_info_json(archive_files, capsys, small_archive):
    assert main(["archive", "info", str(archive_files["native"]), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["num_elites"] == 40 and info["measure_dim"] == 2
    assert (info["obs_dim"], info["action_dim"], info["num_params"]) == (17, 6, 19_596)
    assert info["coverage"] == small_archive.coverage
    import hashlib

    # The checksum a regenerated (not shipped) archive is compared with: the file's own SHA-256.
    assert info["sha256"] == hashlib.sha256(archive_files["native"].read_bytes()).hexdigest()


def test_the_content_checksum_is_the_elites_not_the_files_timings(small_archive, tmp_path, capsys):
    """A regenerated archive's file differs in the generator's wall-clock history; its content checksum does not."""
    import dataclasses

    from lightning_pdiff.archive import save_archive

    exact = dataclasses.replace(small_archive, params=small_archive.params.astype(np.float16).astype(np.float32))
    first = save_archive(dataclasses.replace(exact, metadata={"history": [{"elapsed_s": 107.8}]}), tmp_path / "a.safetensors")
    again = save_archive(dataclasses.replace(exact, metadata={"history": [{"elapsed_s": 111.2}]}), tmp_path / "b.safetensors",
                         param_dtype="float16")
    params = exact.params.copy()
    params[7, 123] = np.float32(params[7, 123] + 1.0)
    changed = save_archive(dataclasses.replace(exact, params=params), tmp_path / "c.safetensors")
    infos = []
    for path in (first, again, changed):
        assert main(["archive", "info", str(path), "--json"]) == 0
        infos.append(json.loads(capsys.readouterr().out))
    assert infos[0]["sha256"] != infos[1]["sha256"]  # the files differ (timings, storage dtype) ...
    assert infos[0]["content_sha256"] == infos[1]["content_sha256"]  # ... what they hold does not
    assert infos[2]["content_sha256"] != infos[0]["content_sha256"]  # one parameter of one elite changes it
    assert main(["archive", "info", str(first)]) == 0
    assert f"content       {infos[0]['content_sha256']}" in capsys.readouterr().out


def test_info_text(archive_files, capsys):
    assert main(["archive", "info", str(archive_files["ppga"]), "--trust-pickle", "--env", "walker2d",
                 "--grid-dims", "10", "10"]) == 0
    out = capsys.readouterr().out
    assert "19,596 parameters" in out and "brax-v1" in out


def test_convert_then_info(tmp_path, archive_files, small_archive):
    dst = tmp_path / "out.safetensors"
    assert main(["archive", "convert", str(archive_files["ppga"]), str(dst), "--trust-pickle",
                 "--env", "walker2d", "--grid-dims", "10", "10"]) == 0
    np.testing.assert_array_equal(load_archive(dst).params, small_archive.params)


def test_errors_are_one_line_and_nothing_is_overwritten(tmp_path, archive_files, capsys):
    dst = tmp_path / "keep.safetensors"
    dst.write_bytes(b"precious")
    assert main(["archive", "convert", str(archive_files["native"]), str(dst)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already exists" in err and "keep.safetensors" in err
    assert dst.read_bytes() == b"precious"
    assert main(["archive", "info", str(archive_files["ppga"])]) == 2
    assert "--trust-pickle" in capsys.readouterr().err


def test_console_script_prints_no_traceback(tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00" * 4)
    proc = subprocess.run([sys.executable, "-m", "lightning_pdiff.cli.main", "archive", "info", str(bad)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "bad.safetensors" in proc.stderr
