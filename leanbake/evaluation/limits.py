"""Memory and work limits of ``leanbake report`` and ``leanbake preview``.

Both commands size their arrays from user options (half-vectors per texel, texels per
level, timed pixels, panel size, sub-samples), so each checks, before any work, that the
options keep the process under :data:`MEMORY_BUDGET` and refuses in one line otherwise.
"""

from __future__ import annotations

from leanbake.errors import BadInput

#: Bytes the arrays sized by an evaluation command's options may take at most.  A few GiB:
#: far below the memory of the machines leanbake runs on (24 GiB here, shared with other
#: jobs), and above what every documented setting needs (the report's defaults stay under
#: 0.2 GiB; the largest documented preview, 320x200 at --supersample 64, under 0.2 GiB).
MEMORY_BUDGET = 4 << 30


def check_memory(need: int, what: str, hint: str) -> None:
    """Refuse in one line when ``need`` bytes exceed :data:`MEMORY_BUDGET`.

    Parameters
    ----------
    need : int
        Estimated peak bytes of what the options ask for.
    what : str
        The options and what they ask for (the message's start, before "need about"), e.g.
        ``--shade-pixels 100000000: timed (texel, half-vector) pairs``.
    hint : str
        Which options to lower.

    Returns
    -------
    None
        BadInput when ``need > MEMORY_BUDGET``.
    """
    if need > MEMORY_BUDGET:
        raise BadInput(f"{what} need about {need / 2**30:.1f} GiB of memory, more than the "
                       f"{MEMORY_BUDGET / 2**30:g} GiB limit; {hint}")
