"""geoexplore.sim: textured worlds, camera renderers, and (elsewhere in this package) the drone and recorder.

Importing this package is cheap; the heavy parts (trimesh, moderngl, embree)
load inside the functions that need them::

    from geoexplore.sim import load_world, make_renderer
    world = load_world("room")
"""


def load_world(name_or_path, omega=None, start_pose=None):
    """See :func:`geoexplore.sim.world.load_world`."""
    from geoexplore.sim.world import load_world as _load

    return _load(name_or_path, omega=omega, start_pose=start_pose)


def list_worlds():
    """See :func:`geoexplore.sim.world.list_worlds`."""
    from geoexplore.sim.world import list_worlds as _list

    return _list()


def make_renderer(world, camera=None, backend="auto", **kwargs):
    """See :func:`geoexplore.sim.renderer.make_renderer`."""
    from geoexplore.sim.renderer import make_renderer as _make

    return _make(world, camera, backend=backend, **kwargs)


__all__ = ["list_worlds", "load_world", "make_renderer"]
