


def require_torch(command: str) -> None:
    """Refuse, in one line, a command that needs torch where the ``train`` extra is not installed."""
    import importlib.util

    from dmca.errors import UserError

    try:
        missing = importlib.util.find_spec("torch") is None
    except ValueError:  # torch is None in sys.modules
        missing = True
    if missing:
        raise UserError(f"{command} needs torch, which comes with the train extra: pip install 'dmca[train]' "
                        "(it pins torch==2.13.0, the CPU build)")

