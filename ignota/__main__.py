"""``python -m ignota``: the command line (:func:`ignota.cli.main`)."""

from ignota.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
