"""User-facing errors.

Every problem a user can cause (a bad cloud, a missing file, an unknown object) raises
`InputError` with a one-line message that names the problem; the command line turns it
into that line on stderr and exit code 2. The shared checks that raise it live in
`jaxgrasp.validate`; inside the library, code trusts its inputs.
"""

from __future__ import annotations


class InputError(ValueError):
    """A problem with what the user passed in; the message is meant for them."""
