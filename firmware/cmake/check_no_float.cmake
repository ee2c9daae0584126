# check_no_float.cmake - post-build check: does the image call soft-float helpers (__aeabi_f*, __aeabi_d*)?
# The control path is fixed point only (docs/ARCHITECTURE.md); a helper in the image means float crept in.
# Invoked by firmware/CMakeLists.txt with -DNM=<nm> -DELF=<image> -DFATAL=<0|1>.
execute_process(COMMAND ${NM} -u -g ${ELF} OUTPUT_VARIABLE _undef)
execute_process(COMMAND ${NM} -g --defined-only ${ELF} OUTPUT_VARIABLE _syms)
string(REGEX MATCHALL "__aeabi_([fd][a-z0-9]+|u?i2[fd]|u?l2[fd])" _hits "${_undef}${_syms}")
if(_hits)
  list(REMOVE_DUPLICATES _hits)
  string(REPLACE ";" " " _hits "${_hits}")
  if(FATAL)
    message(FATAL_ERROR "${ELF}: soft-float helpers linked in: ${_hits}")
  else()
    message(WARNING "${ELF}: soft-float helpers linked in (float on the MCU?): ${_hits}")
  endif()
endif()
