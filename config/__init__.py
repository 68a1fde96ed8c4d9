"""The product's configuration files and robot model, installed with it as package data
(``importlib.resources.files("isr_teleop_config")``): ``sim.toml`` (the simulated rig, the default),
``piper_alicia.toml`` (the real rig) and ``piper_description.urdf`` (the Piper's kinematic chain)."""
