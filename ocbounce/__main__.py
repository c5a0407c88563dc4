"""``python -m ocbounce``: the command line."""

from ocbounce.cli import main

if __name__ == "__main__":  # pragma: no cover
    main()
