"""flexcart_plant: the rig's model core (params, model, rig) and its ROS 2 plant node.

The core modules import no ROS; only plant_node does.
"""
