"""Torch modules and files in the original layouts: AST, MineCLIP, the mapping networks and
the prior."""
