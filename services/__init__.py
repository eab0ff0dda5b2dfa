"""natnav services: gateway, extractor, localizer, map service, and their shared runtime."""
