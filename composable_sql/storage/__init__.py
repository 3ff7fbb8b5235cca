"""Where policies live: a policy folder, a one-file ``.pt``, the versioned registry, cards, spaces as JSON and crash-
safe writes.
"""
