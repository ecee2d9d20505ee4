"""Controllers: tracking PD, robot PID, workspace limits, hit timing."""
