"""One router per resource; ``ROUTERS`` is what ``app.api.create_app`` mounts."""
