"""deploy: running microforce on one host or many — the router, the demo (`up`), status,
launching a host's share of a deployment, and the configuration files beside this module."""
