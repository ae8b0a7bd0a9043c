"""The method's steps, one module each, in the order the data flows (paper §4).

The registry that lists them (ORDER) and hands the project to the core is `econsg/__init__.py`,
the composition root; nothing here runs when a stage is imported, so editing the registry does not
touch any stage's key.
"""
