"""One exit convention for every command-line tool (training.* and lidar_grounding_ros.*).

- 0: done.
- 2 (``BAD_INPUT``): bad input: bad arguments (argparse exits 2 itself), a missing or invalid file, a
  value that fails validation. ``ValueError`` (incl. ``json.JSONDecodeError`` and :class:`BadInput`),
  ``FileNotFoundError``, ``FileExistsError``, ``NotADirectoryError`` and ``IsADirectoryError`` from
  ``main`` mean bad input: one line ``error: ...`` on stderr.
- 1 (``FAILURE``): a failure while running. :class:`Failure` and ``TimeoutError`` print one line
  ``error: ...``; any other exception prints its traceback, then that line.
- 130: interrupted (Ctrl-C).

A tool's ``main(argv=None) -> int`` is ``return run_main(_main, argv)``, where ``_main`` parses the
arguments, does the work and may return a code itself; so ``main([...])`` in a test returns the code
and ``sys.exit(main())`` exits with it. The grounder node follows the same codes (2 for a bad
checkpoint or parameter at start-up).
"""
from __future__ import annotations

import sys
import traceback

OK = 0
FAILURE = 1
BAD_INPUT = 2
INTERRUPTED = 130

INPUT_ERRORS = (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError)


class BadInput(ValueError):
    """Bad input that is not a ValueError/FileNotFoundError already (e.g. a missing key in a file)."""


class Failure(RuntimeError):
    """An expected failure while running (e.g. nobody subscribed): exit 1 with its message, no traceback."""


def _line(error: BaseException) -> str:
    text = str(error) if not isinstance(error, KeyError) else str(error.args[0] if error.args else error)
    return text.strip() or type(error).__name__


def run_main(main, argv=None) -> int:
    """``main(argv)`` with its exceptions mapped to the exit codes above (SystemExit passes through)."""
    try:
        code = main(argv)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return INTERRUPTED
    except INPUT_ERRORS as e:
        print(f"error: {_line(e)}", file=sys.stderr)
        return BAD_INPUT
    except (Failure, TimeoutError) as e:
        print(f"error: {_line(e)}", file=sys.stderr)
        return FAILURE
    except Exception as e:  # noqa: BLE001 - the convention: any other failure is exit 1, with its traceback
        traceback.print_exc()
        print(f"error: {type(e).__name__}: {_line(e)}", file=sys.stderr)
        return FAILURE
    return OK if code is None else int(code)
