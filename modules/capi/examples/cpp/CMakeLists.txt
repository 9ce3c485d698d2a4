# The C++ example modules, built as a user builds them: against the installed tca
# library and headers (tools/capi.py installs them into a prefix, by default
# ~/.cache/tca/capi/prefix):
#
#   cmake -S modules/capi/examples/cpp -B build -DCMAKE_PREFIX_PATH=$HOME/.cache/tca/capi/prefix
#   cmake --build build
#
# Without CMake:  c++ -std=c++17 range_sensor.cpp $(pkg-config --cflags --libs tca) -o range_sensor
# (with PKG_CONFIG_PATH=<prefix>/lib/pkgconfig).
#
# -DTCA_SANITIZE=ON builds with AddressSanitizer and UndefinedBehaviorSanitizer (what
# tests/test_cpp.py runs).
cmake_minimum_required(VERSION 3.16)
project(tca_cpp_examples LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)

find_package(tca CONFIG REQUIRED)   # the imported target tca::tca: libtca_c, tca.h and tca.hpp

option(TCA_SANITIZE "build with -fsanitize=address,undefined" OFF)

foreach(prog range_sensor asker)
  add_executable(${prog} ${prog}.cpp)
  target_link_libraries(${prog} PRIVATE tca::tca)
  target_compile_options(${prog} PRIVATE -Wall -Wextra -Wpedantic -Werror)
  if(TCA_SANITIZE)
    target_compile_options(${prog} PRIVATE -fsanitize=address,undefined -fno-sanitize-recover=all
                                           -fno-omit-frame-pointer -g)
    target_link_options(${prog} PRIVATE -fsanitize=address,undefined)
  endif()
endforeach()
