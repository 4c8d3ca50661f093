"""driverstyle: driver profiles from driving demonstrations (SUMO, Style BC, IDM calibration).

Importing driverstyle registers its gymnasium environment, ``driverstyle/CarFollowing-v0``
(gymnasium 1.x no longer loads plugins' entry points, so the import is what registers it, as
``import highway_env`` registers highway-env's). The registration names the class by its
entry-point string: nothing of SUMO or the environment is imported until ``gymnasium.make``.
"""

__version__ = "0.1.0"

#: The id of :class:`driverstyle.envs.CarFollowingEnv` in gymnasium's registry.
ENV_ID = "driverstyle/CarFollowing-v0"


def register_envs() -> None:
    """Register :data:`ENV_ID` with gymnasium; calling it again (a re-import) does nothing."""
    from gymnasium.envs.registration import register, registry

    if ENV_ID not in registry:
        register(id=ENV_ID, entry_point="driverstyle.envs:CarFollowingEnv")


register_envs()
