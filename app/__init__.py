"""singlelink REST service, storage and CLI (``singlelink``); see README "REST service"."""

__version__ = "0.1.0"
