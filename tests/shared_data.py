"""Where the read-only shared data lies: ``../shared/data`` beside the project root.

Tests that use it skip when it is absent (a clone without the shared folder beside it).
The hand card ``fixtures/menagerie_allegro/card.toml`` points at the same folder by a
relative path, so this is the one place that knows where it is.
"""

from pathlib import Path

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
CONTACTDB_MESHES = SHARED_DATA / "contactdb_meshes"
MENAGERIE_ALLEGRO_XML = SHARED_DATA / "menagerie_wonik_allegro" / "right_hand.xml"
