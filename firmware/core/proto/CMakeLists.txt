# Protocol codec: generated message codec + hand-written framing. Portable, no heap.
add_library(mflc_proto STATIC frame.c mflc_msgs.c can.c slcan.c)
target_include_directories(mflc_proto PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
