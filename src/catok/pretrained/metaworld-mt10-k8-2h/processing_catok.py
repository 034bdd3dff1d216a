"""Lets AutoProcessor.from_pretrained(this folder, trust_remote_code=True) load it: the
code is the installed catok package's (pip install catok); nothing else runs from here."""

from catok.processor import CATokProcessor

__all__ = ["CATokProcessor"]
