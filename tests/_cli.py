"""Running the ``needleshape`` command in-process, as the CLI tests do."""

from needleshape.cli import main


def run(argv, capsys) -> tuple[int, str, str]:
    """``main(argv)``: (exit code, stdout, stderr); argparse's exits count as exit codes."""
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err
