"""Thin transports: CAN buses (python-can virtual / socketcan, or hw_sim's own slcan
USB-CAN adapter on a pty), laser telegrams (serial pty, UDP) and ground truth (Zenoh).

Each sink has the same small shape: ``send(...) -> bool`` (False = dropped, counted),
``stats`` and ``close()``. :func:`hw_sim.transports.factory.open_can_sink` and
:func:`~hw_sim.transports.factory.open_laser_sink` choose one by name.
"""
