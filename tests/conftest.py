"""Test-wide settings."""

import os

from hypothesis import settings

# Property tests draw the same examples on every run (a CI failure can be replayed exactly);
# TT_HYPOTHESIS=explore draws new ones, to look for more.
settings.register_profile("repeatable", derandomize=True, print_blob=True)
settings.register_profile("explore", derandomize=False, print_blob=True)
settings.load_profile("explore" if os.environ.get("TT_HYPOTHESIS") == "explore" else "repeatable")
