"""Installs the network guard in every Python process a test starts (see prex_network_guard)."""

import os

if os.environ.get("PREX_NETWORK_GUARD_LOG"):
    import prex_network_guard

    prex_network_guard.install()
