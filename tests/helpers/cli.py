"""Running the ``citygeo`` CLI in-process and checking its one-line errors."""

from __future__ import annotations

from pipeline.cli import main as cli


def fails(capsys, argv: list, *needles: str) -> str:
    """The CLI exits 2 with exactly one stderr line ``citygeo: error: ...`` holding every needle; returns it."""
    rc = cli([str(a) for a in argv])
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert rc == 2, (argv, captured.out, err)
    assert err.startswith("citygeo: error: ") and "\n" not in err, err
    assert "Traceback" not in err
    for n in needles:
        assert n in err, (n, err)
    return err
