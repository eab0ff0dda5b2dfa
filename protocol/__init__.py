"""natnav's wire contract: stream registry, message codecs, CAN frames and laser telegrams.

Everything here is pure: no Zenoh, socket, CAN or clock access. Services and hw_sim
wrap these codecs in thin transport adapters.
"""
