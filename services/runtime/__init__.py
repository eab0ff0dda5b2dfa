"""The natnav service runtime: layered config, Zenoh sessions, nodes with health and
liveliness, the process launcher, and the command-line tools (status, echo, router).

See docs/runtime.md for the contract.
"""
