"""The Zenoh router of the stack: authentication and access control for every service."""
