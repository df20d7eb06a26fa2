// driver.hpp - the `loca` program's namespace. The driver (examples/driver/) is a layer of its
// own over the library: its code lives in namespace driver, which sees the library's names, and
// its detail and io namespaces see the library's detail and io. Nothing here is part of the
// library.
#ifndef LOCA_DRIVER_DRIVER_HPP
#define LOCA_DRIVER_DRIVER_HPP

#include "loca.hpp"

namespace driver {
using namespace loca;
namespace detail {
using namespace loca::detail;
}
namespace io {
using namespace loca::io;
}
}  // namespace driver

#endif
