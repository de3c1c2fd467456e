"""The tail of the report CLIs (open_loop, keypose_sensitivity, val_loss): compute, print
the table, write the JSON; a user error or an unreadable path is one line and status 2."""

from __future__ import annotations

import sys
from collections.abc import Callable

from ppi_jax import errors


def run_report(compute: Callable[[], dict], format_table: Callable[[dict], str],
               json_path: str | None) -> int:  # fmt: skip
    """Exit status: 0 after printing ``format_table(compute())`` (and writing the result to
    ``json_path`` atomically when given), 2 with ``error: ...`` on stderr when ``compute``
    raises an ``errors.UserError`` or an ``OSError``."""
    try:
        result = compute()
    except (errors.UserError, OSError) as error:
        print(f"error: {errors.one_line(error)}", file=sys.stderr)
        return 2
    print(format_table(result))
    if json_path:
        errors.write_json_atomic(json_path, result, indent=2)
        print(f"wrote {json_path}")
    return 0
