"""Backbones written in plain torch.nn with pretrained-weight loaders."""
