"""nightloc training: condition-expert descriptor networks in plain torch.nn."""
