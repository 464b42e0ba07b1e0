"""What the line server's services tell the plant's monitoring: Prometheus metrics and health endpoints."""
