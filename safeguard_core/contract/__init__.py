"""The plugin contract: the component kinds, the register hooks, the registry, the errors, the world and
reference types, and the input checks every plugin answer passes through. Imports no other layer.
"""
