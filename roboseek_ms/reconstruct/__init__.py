"""Real2sim: the proxy-real object library, asset packages, convex decomposition."""
