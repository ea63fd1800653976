"""The NOCS object categories and their symmetry, in one place."""

from __future__ import annotations

#: NOCS categories in class-id order (class id = index + 1; 0 is background).
CATEGORIES: tuple[str, ...] = ("bottle", "bowl", "camera", "can", "laptop", "mug")

#: Categories whose rotation about the object's y axis is unobservable.
SYMMETRIC_CATEGORIES: frozenset[str] = frozenset({"bottle", "bowl", "can"})

#: The mug is y-symmetric only while its handle is hidden.
HANDLE_CATEGORY = "mug"


def category_index(name: str) -> int:
    """Index of a category name in :data:`CATEGORIES` (class id − 1).

    Raises:
        ValueError: Naming the unknown category and the known ones.
    """
    try:
        return CATEGORIES.index(name)
    except ValueError:
        raise ValueError(
            f"unknown category {name!r}; expected one of: {', '.join(CATEGORIES)}"
        ) from None

