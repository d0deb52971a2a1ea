"""What every service needs: deployment settings, the zenoh bus, logging."""
