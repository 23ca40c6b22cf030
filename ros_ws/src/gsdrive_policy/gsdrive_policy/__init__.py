"""GSDrive policy: the network and inference API (core) and the policy node (ros)."""
