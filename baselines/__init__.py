"""Baseline methods in the RoboSeek harness, plugged in through the ``roboseek_ms.methods``
entry-point group (``pyproject.toml``). They use the package; it never imports them."""
