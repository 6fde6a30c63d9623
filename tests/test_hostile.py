"""Hostile input, one class at a time: each is refused in one line that names the file or key."""

import pytest

from pwmctl.cli import main
from pwmctl.closedloop.executors import _connect
from pwmctl.params import ParameterError


def test_files_nested_beyond_any_parser_are_refused_in_one_line(tmp_path, capsys):
    deep_toml = tmp_path / "deep.toml"
    deep_toml.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    deep_json = tmp_path / "deep.json"
    deep_json.write_text("[" * 100000 + "]" * 100000)
    for argv, expected in ((["scenario", "check", str(deep_toml)], "nested too deeply to be a scenario"),
                           (["export", str(deep_json), "--out", str(tmp_path / "o")], "cannot read a controller"),
                           (["report", "--model", str(deep_json), "--controller", str(deep_json), "--out",
                             str(tmp_path / "r")], "cannot read a model (nested too deeply")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and expected in err[0] and "deep." in err[0], err
    assert not (tmp_path / "o").exists() and not (tmp_path / "r").exists()


@pytest.mark.parametrize("address", ["not a url", "http://host:8786", "tcp://", "host", ""])
def test_a_scheduler_address_that_is_not_one_is_refused_at_once(address):
    import distributed  # noqa: F401 - the test extra installs it: without it this fails, as the Dask tests do
    with pytest.raises(ParameterError, match="must be a Dask scheduler's address"):
        _connect(address, 30.0)
