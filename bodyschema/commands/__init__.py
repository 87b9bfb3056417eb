"""The sub-commands of ``bodyschema``: each module registers its own (``register(sub)``)."""
