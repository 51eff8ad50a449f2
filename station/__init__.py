"""The station: service, job queue, dashboard, configuration and the `station` command line."""
