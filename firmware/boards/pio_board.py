"""PlatformIO pre-script: the environment's board file -> mflc_board.h, as the CMake build does it.

platformio.ini names the board file per environment (`custom_mflc_board = feather_f405`, optionally
`custom_mflc_baud = 921600`); tools/boardgen.py validates it and writes the header into the build directory.
The per-byte link path (the port's link_usart.c and libc_min.c, the framing frame.c) is compiled -O2 on top of the
image's -Os -flto, as in firmware/CMakeLists.txt; the port's start-up and report code and the message codec stay -Os.
"""
import sys
from pathlib import Path

Import("env")  # noqa: F821 - provided by PlatformIO's SCons environment

project = Path(env.subst("$PROJECT_DIR"))  # noqa: F821
sys.path.insert(0, str(project.parent / "tools"))
import boardgen  # noqa: E402

name = env.GetProjectOption("custom_mflc_board", "")  # noqa: F821
if not name:
    sys.exit("platformio.ini: this environment needs custom_mflc_board = <firmware/boards/NAME.toml>")
baud = env.GetProjectOption("custom_mflc_baud", "")  # noqa: F821
try:
    board = boardgen.with_baud(boardgen.load(boardgen.board_path(str(project / "boards" / f"{name}.toml"))),
                               int(baud) if baud else None)
except boardgen.BoardError as e:
    sys.exit(f"board {name}: {e}")
out = Path(env.subst("$BUILD_DIR")) / "generated" / "mflc_board.h"  # noqa: F821
boardgen.write_if_changed(out, boardgen.header(board))
env.Append(CPPPATH=[str(out.parent)])  # noqa: F821


FAST = ("/port/stm32f405/link_usart.c", "/port/stm32f405/libc_min.c", "/core/proto/frame.c")


def _fast(env, node):  # noqa: ANN001 - SCons middleware signature
    path = node.get_path().replace("\\", "/")
    if path.endswith(FAST):
        return env.Object(node, CCFLAGS=env["CCFLAGS"] + ["-O2"])
    return node


env.AddBuildMiddleware(_fast)  # noqa: F821
