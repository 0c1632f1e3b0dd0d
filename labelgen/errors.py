"""The error base class of labelgen (a leaf module: nothing of labelgen is imported here).

Public: :class:`LabelgenError`.

Every user-facing error derives from :class:`LabelgenError`; its message is one line that names
the file or key at fault and the fix. The command line catches exactly this class (and
``OSError``) and prints the message; any other exception is a bug and stays a traceback.
"""

from __future__ import annotations

__all__ = ["LabelgenError"]


class LabelgenError(Exception):
    """A user-facing error: one line naming the file/key and the fix."""
