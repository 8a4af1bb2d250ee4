"""Launching udwer: the ``udwer`` command, the local multi-process launcher, the Zenoh router."""
