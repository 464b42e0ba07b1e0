"""What stations and services both import: errors, sensor model, records, wire contract, configuration."""
