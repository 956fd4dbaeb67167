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
