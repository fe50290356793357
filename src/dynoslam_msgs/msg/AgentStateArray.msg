std_msgs/Header header
AgentState[] agents
