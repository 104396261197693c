"""Starting and steering rigs: the launcher, multi-host rigs and the operator commands' client."""
