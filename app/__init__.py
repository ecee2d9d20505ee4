"""pongbot appliance: supervisor, API, 3-D scene, CLI."""
