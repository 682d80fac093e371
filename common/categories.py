"""The paper's ten industrial categories (its Table of results, in that order).

Category id = index + 1 everywhere on the wire and on disk; 0 is background / no object.
"""

CATEGORIES: tuple[str, ...] = (
    "bottles",
    "cans",
    "chains",
    "cloth",
    "gloves",
    "metal_objects",
    "pipe_joints",
    "plastic_pipe",
    "sponges",
    "wood_blocks",
)
BACKGROUND_ID = 0


def category_id(name: str) -> int:
    try:
        return CATEGORIES.index(name) + 1
    except ValueError:
        raise ValueError(f"category: unknown class {name!r}; known: {', '.join(CATEGORIES)}") from None
