"""The model backends: the seams where foundation models plug in.

One subpackage per model role (see shared/DESIGN.md section 4). Each role
is a typing.Protocol with embedded (CPU, no weights) and remote
implementations; which one serves a role is scenario configuration.
"""
