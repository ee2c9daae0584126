# Protocol tests: framing properties and the golden vectors, decoded and re-encoded byte-exact by C.
set(MFLC_PROTO_SRC ${MFLC_FIRMWARE_DIR}/core/proto/frame.c ${MFLC_FIRMWARE_DIR}/core/proto/mflc_msgs.c)

add_executable(test_frame test_frame.c ${MFLC_PROTO_SRC})
target_include_directories(test_frame PRIVATE ${MFLC_FIRMWARE_DIR}/core/proto)
add_test(NAME proto_frame COMMAND test_frame)

# Randomly corrupted frames fed to the deframer: none may be accepted (bounded here; bench/corrupt_frames.py
# runs 10^7). Deterministic for its seed.
add_executable(corrupt_frames corrupt_frames.c ${MFLC_PROTO_SRC})
target_include_directories(corrupt_frames PRIVATE ${MFLC_FIRMWARE_DIR}/core/proto)
add_test(NAME proto_corrupt_frames COMMAND corrupt_frames 1000000 1)

# proto_tool: the C side of the Python cross tests, and the golden vector check.
add_executable(proto_tool proto_tool.c ${MFLC_PROTO_SRC})
target_compile_definitions(proto_tool PRIVATE MFLC_PROTO_PRINT)
target_include_directories(proto_tool PRIVATE ${MFLC_FIRMWARE_DIR}/core/proto)
add_test(NAME proto_vectors COMMAND proto_tool ${MFLC_REPO_DIR}/protocol/vectors/vectors.txt)

# Stand-alone build of the fuzz harness: replays the committed corpus and runs seeded random inputs.
add_executable(fuzz_proto_standalone ${MFLC_REPO_DIR}/tests/fuzz/fuzz_proto.c ${MFLC_PROTO_SRC})
target_compile_definitions(fuzz_proto_standalone PRIVATE MFLC_FUZZ_STANDALONE)
target_include_directories(fuzz_proto_standalone PRIVATE ${MFLC_FIRMWARE_DIR}/core/proto)
file(GLOB MFLC_FUZZ_CORPUS ${MFLC_REPO_DIR}/tests/fuzz/corpus/*)
add_test(NAME fuzz_proto_replay COMMAND fuzz_proto_standalone -n 20000 ${MFLC_FUZZ_CORPUS})

# The CAN mapping and the SLCAN line codec.
add_executable(test_can test_can.c ${MFLC_FIRMWARE_DIR}/core/proto/can.c ${MFLC_FIRMWARE_DIR}/core/proto/slcan.c
               ${MFLC_PROTO_SRC})
target_include_directories(test_can PRIVATE ${MFLC_FIRMWARE_DIR}/core/proto)
add_test(NAME proto_can COMMAND test_can)
