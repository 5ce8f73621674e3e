"""The writers of the project's Fast DDS profile (rosenv.fastdds_profiles): a sample sent to a
remote reliable reader does not wake the participant's event thread.

Fast DDS marks a sample sent to a remote reliable reader "underway" and restarts that reader's
nack-suppression timer; at the default duration of 0 every restart found the timer idle and woke
the event thread, which then took the writer's mutex from the publishing thread: 7 wakes of the
plant's per lockstep tick. With the profile's 5 ms the timer runs at most every 5 ms. The test
counts the event thread's voluntary context switches while a writer in one process sends N
samples to a reader in another, and checks that the reader got them all, in order.
"""
import subprocess
import sys
import tempfile
from pathlib import Path

from flexcart_tools.graph import rosenv
from flexcart_tools.graph.launcher import pick_domain_id

N = 2000

READER = """
import sys, rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, HistoryPolicy, ReliabilityPolicy
from flexcart_msgs.msg import EncoderCounts
n = int(sys.argv[1])
rclpy.init()
node = Node('profile_reader')
got = []
node.create_subscription(EncoderCounts, 'encoder', lambda m: got.append(m.sample),
                         QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE))
print('up', flush=True)
while rclpy.ok() and len(got) < n:
    rclpy.spin_once(node, timeout_sec=0.5)
print('in order' if got == list(range(n)) else f'out of order: {got[:10]}', flush=True)
node.destroy_node()
rclpy.shutdown()
"""

WRITER = """
import os, sys, time, rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from flexcart_msgs.msg import EncoderCounts
from flexcart_runtime import wire
from flexcart_runtime.data_qos import data_qos
n = int(sys.argv[1])
rclpy.init()
node = Node('profile_writer')
pub = node.create_publisher(EncoderCounts, 'encoder', data_qos('lockstep', 1000))
while pub.get_subscription_count() < 1:
    time.sleep(0.01)
time.sleep(0.5)                      # the reader's side of the match

def event_thread_wakes():
    total = 0
    for tid in os.listdir('/proc/self/task'):
        if open(f'/proc/self/task/{tid}/comm').read().startswith('dds.ev'):
            for line in open(f'/proc/self/task/{tid}/status'):
                if line.startswith('voluntary_ctxt_switches'):
                    total += int(line.split()[1])
    return total

image = wire.EncoderCountsWire(2, 'profile_writer')
before = event_thread_wakes()
for k in range(n):
    pub.publish(image.pack(0, k, k, (k, -k)))
wakes = event_thread_wakes() - before
pub.wait_for_all_acked(Duration(seconds=30))
print('wakes', wakes, flush=True)
node.destroy_node()
rclpy.shutdown()
"""


def test_samples_sent_to_a_remote_reliable_reader_do_not_wake_the_event_thread_each():
    with tempfile.TemporaryDirectory(prefix='flexcart-writer-profile-') as d:
        profiles = rosenv.fastdds_profiles_file(Path(d))
        env = rosenv.child_environment(ROS_DOMAIN_ID=str(pick_domain_id()), ROS_LOG_DIR=d,
                                       FASTRTPS_DEFAULT_PROFILES_FILE=str(profiles),
                                       FASTDDS_DEFAULT_PROFILES_FILE=str(profiles))
        reader = subprocess.Popen([sys.executable, '-c', READER, str(N)], env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)
        try:
            assert reader.stdout.readline().strip() == 'up'
            writer = subprocess.run([sys.executable, '-c', WRITER, str(N)], env=env, capture_output=True,
                                    text=True, timeout=120)
            out, err = reader.communicate(timeout=60)
        finally:
            reader.kill()
            reader.wait()
    assert writer.returncode == 0, writer.stderr[-2000:]
    assert reader.returncode == 0 and out.strip() == 'in order', (out, err[-2000:])
    wakes = int(writer.stdout.split()[-1])
    # One wake per sample at Fast DDS's default (N or more); with 5 ms, one per 5 ms of sending
    # plus the 20 ms heartbeats: ~25 here for the ~0.1 s the samples take, a few hundred when
    # sending takes a second on a loaded machine.
    assert wakes < N // 4, f'{wakes} wakes of the event thread for {N} samples'
