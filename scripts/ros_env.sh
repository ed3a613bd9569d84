# Source before starting anything that uses rclpy: DDS stays on this machine (DESIGN.md 8).
# Discovery only on localhost, a random domain per run, and shared-memory-only Fast DDS.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-$(( (RANDOM % 100) + 1 ))}
export FASTDDS_BUILTIN_TRANSPORTS=${FASTDDS_BUILTIN_TRANSPORTS:-'SHM?max_msg_size=4MB&sockets_size=16MB'}
export RMW_IMPLEMENTATION=${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}
