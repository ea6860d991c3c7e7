"""wip"""


def register(sub):
    pass
