"""pongbot core: the real-time visual-control library (no web, no viser)."""
