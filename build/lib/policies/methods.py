"""Names of the learned methods, importable without torch (the CLI lists them)."""

METHODS = ("hdwdrl", "hdwdrl-no-eac", "hdwdrl-no-sws", "static", "dynamic")
