"""The pd_controller executable's entry point (signals taken over before the heavy imports)."""
from flexcart_runtime.node_entry import run


def main(args=None) -> int:
    return run('flexcart_controller.pd_node', args)
