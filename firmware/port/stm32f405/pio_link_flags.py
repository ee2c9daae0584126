"""PlatformIO post-script: give the link the same CPU/ABI flags as compilation and write a map file.

PlatformIO passes build_flags to the compiler; the linker must see -mfloat-abi=soft too, or it picks a
different libgcc multilib than the objects were built for.
"""
Import("env")  # noqa: F821 - provided by PlatformIO's SCons environment

env.Append(  # noqa: F821
    # stm32f405.ld INCLUDEs its siblings from this directory
    LIBPATH=[env.subst("$PROJECT_DIR/port/stm32f405")],  # noqa: F821
    LINKFLAGS=[
        "-mcpu=cortex-m4",
        "-mthumb",
        "-mfloat-abi=soft",
        "-flto",  # the objects are compiled -flto (platformio.ini): the link does the optimisation
        "-Wl,--gc-sections",
        "-Wl,-Map=${BUILD_DIR}/${PROGNAME}.map",
    ]
)
