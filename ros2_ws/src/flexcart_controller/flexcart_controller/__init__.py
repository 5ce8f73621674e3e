"""flexcart_controller: the discrete filtered PD law (pd) and its ROS 2 node (pd_node).

pd imports no ROS; only pd_node does.
"""
