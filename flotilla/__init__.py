"""Flotilla's daemons' common shell (config, REST API, app factory) and the ``flotilla`` CLI."""
