"""pytest plugin (entry point `pytest11` of flexcart-tools): the `flexcart_rig` fixture.

    def test_my_controller(flexcart_rig):
        node = MyController(context=flexcart_rig.context)   # encoder in, motor_command out
        flexcart_rig.add_node(node)
        run = flexcart_rig.run(5.0, initial_position=0.0)   # plant parameters as keywords
        assert run.meets_spec(0.01)

Each test gets a `rig_harness.FlexcartRig` of its own (own rclpy Context on a random ROS domain,
discovery on LOCALHOST), closed after the test: the rig's nodes and the user's are destroyed and
the Context is shut down. rclpy is imported only when a test asks for the fixture, so the plugin
costs nothing in a pytest run that does not use it.
"""
from __future__ import annotations

import pytest


@pytest.fixture
def flexcart_rig():
    """A lockstep flexcart plant for your controller node (see flexcart_tools.graph.rig_harness)."""
    from .rig_harness import FlexcartRig
    rig = FlexcartRig()
    try:
        yield rig
    finally:
        rig.close()
