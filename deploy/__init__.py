"""Deployment files shipped with natnav, read at run time (no code here).

``zenoh/`` the Zenoh session and router configs, ``profiles/`` the launch profiles of
``natnav launch``, ``systemd/`` the units, ``gateway.example.toml`` a commented gateway
config. A package only so that the wheel installs them next to the code: commands find
them through :data:`protocol.paths.DEPLOY_DIR`, in a checkout and in an installed wheel.
"""
