"""Training flags that name a count or a period refuse impossible values, naming the flag."""

from __future__ import annotations

import pytest

from pipeline.commands.main import main as cli_main


@pytest.mark.parametrize(
    "flag,value,says",
    [
        ("--ckpt-every", "-1", "must be 0 (never) or more"),
        ("--val-every", "-10", "must be 0 (never) or more"),
        ("--threads", "0", "must be a positive integer"),
    ],
)
def test_negative_periods_and_zero_threads_are_refused(tmp_path, capsys, flag, value, says):
    with pytest.raises(SystemExit) as e:
        cli_main(
            [
                "train",
                str(tmp_path),
                "--out",
                str(tmp_path / "run"),
                "--preset",
                "fast",
                flag,
                value,
            ]
        )
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert flag in err and says in err
    assert not (tmp_path / "run").exists()
