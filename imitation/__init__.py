"""imitation: DAgger from the non-local Follower Stopper expert to a local MLP driving policy."""
