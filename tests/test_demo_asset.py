"""The demo that ships: assets/demo must match the default parameters, or a new user's demo rebuilds it all."""

from vista_core.experiments import demo
from vista_core.params import VistaParams


def test_the_shipped_demo_is_servable_with_the_default_parameters():
    # a changed default needs a re-export (assets/README.md gives the two commands); without it the first
    # `vista demo` of every new user tracks, maps and searches for half an hour instead of serving at once
    assert demo.shipped_demo(demo.ASSETS, VistaParams()) is None
