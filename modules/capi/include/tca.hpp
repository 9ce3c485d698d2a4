/*
 * tca.hpp -- a header-only C++17 wrapper over the C API of tca (tca.h).
 *
 *   #include <tca.hpp>
 *
 *   tca::Module m("ranger");                               // tca_module_new_lang (no I/O yet)
 *   m.handle("range", tca::query, "{x: double, y: double}", "double",
 *            [](const tca::Value& p) { return std::hypot(p["x"].as<double>(), p["y"].as<double>()); });
 *   m.connect();
 *   m.bb().set("ranger.ready", true);
 *   m.run();                                               // until SIGINT/SIGTERM or m.stop()
 *
 * and from another module: m.query("range", {{"x", 3.0}, {"y", 4.0}}).as<double>() == 5.0.
 *
 * Link: CMake find_package(tca CONFIG) -> target tca::tca, or pkg-config --cflags --libs tca.
 *
 * RULES (those of tca.h, in C++ terms)
 *
 * Values.  tca::Value owns a tca_value: move-only, freed by its destructor; copy it with
 *   clone().  tca::View is a non-owning reader of a value (what operator[] returns, like
 *   std::string_view): valid while the value it reads lives and is not changed.  A
 *   handler's input is a `const tca::Value&` that only borrows the library's value for the
 *   call: clone() what you keep.  as_span<T>() is a view of a numeric array without a copy
 *   when the array is stored as T (a decoded `<double:n>` read as double, a
 *   std::vector<double> you built); otherwise the library converts it once and keeps the
 *   converted copy in the value.  It lives as long as the value (unchanged).
 *
 * Errors.  Every failure of the C API is thrown as a tca::Error (code(), kind(), msg(),
 *   module(), what()), of the subclass of its code: tca::Timeout, tca::ModuleDied,
 *   tca::Inconsistent, tca::NotFound, ... (the tree mirrors Python's tca.errors; it is
 *   drawn below).  A value read as the wrong type (as<double>() of a string, a missing field)
 *   is tca::InvalidArgument.
 *
 * Handlers.  Any callable taking `const tca::Value&` (or nothing) and returning a value
 *   (anything tca::Value is built from), a tca::View (cloned), or void (no data).  No
 *   exception crosses into the C library: one that leaves a handler becomes the error
 *   answer -- a tca::TaskFailed fails a goal or command on purpose (`task_failed`), a
 *   tca::Error from a nested call (tca::Timeout, tca::ModuleDied, ...) is passed on with
 *   its kind, anything else (std::exception or not) is `handler_failed` with what().
 *   Handlers run on the module's worker threads (several at once with
 *   Module::resource(m.name(), n)); capture what they share safely.  The Module owns the
 *   handlers and keeps them until the module is freed.
 *
 * Tasks.  m.expand_goal(name, data) and m.execute_command(name, data) post a goal or a
 *   command (inside a goal's or command's handler: as a child of the node being handled)
 *   and return its node; m.wait(node) blocks until it ends (tca::TaskFailed if it failed).
 *   Inside a handler, tca::this_handler::sender(), node(), killed() and suspended() tell
 *   about the message being handled.
 *
 * Threads.  A tca::Module may be used from any thread at once (query, inform, broadcast,
 *   bb(), stop()), also from inside a handler; it must not be destroyed while another
 *   thread uses it.  A tca::Value is not synchronised (concurrent reads are safe).
 */
#ifndef TCA_HPP
#define TCA_HPP

#include <tca.h>

#include <cstddef>
#include <cstdint>
#include <cstring>
#include <exception>
#include <functional>
#include <initializer_list>
#include <limits>
#include <memory>
#include <optional>
#include <stdexcept>
#include <string>
#include <string_view>
#include <type_traits>
#include <utility>
#include <vector>

namespace tca {

// ------------------------------------------------------------------------------- errors

/// A failure of tca: the C API's tca_error as an exception.
class Error : public std::runtime_error {
public:
    Error(int code, std::string kind, std::string msg, std::string module, const std::string& message)
        : std::runtime_error(message), code_(code), kind_(std::move(kind)), msg_(std::move(msg)),
          module_(std::move(module)) {}
    /// The tca_code (TCA_E_TIMEOUT, ...).
    int code() const noexcept { return code_; }
    /// The wire name of the kind: "timeout", "module_died", ...
    const char *kind() const noexcept { return kind_.c_str(); }
    /// The message name involved ("" if none).
    const std::string &msg() const noexcept { return msg_; }
    /// The module involved: the remote one when known, else this one ("" if none).
    const std::string &module() const noexcept { return module_; }

protected:
    Error(int code, const std::string &message) : Error(code, tca_code_name(code), "", "", message) {}

private:
    int code_;
    std::string kind_, msg_, module_;
};

#define TCA_HPP_ERROR(Name, Base, Code)                                                               \
    class Name : public Base {                                                                        \
    public:                                                                                           \
        explicit Name(const std::string &message) : Base(Code, message) {}                           \
        Name(std::string msg, std::string module, const std::string &message)                         \
            : Base(Code, tca_code_name(Code), std::move(msg), std::move(module), message) {}          \
                                                                                                      \
    protected:                                                                                        \
        using Base::Base;                                                                             \
    };

// The tree (one class per tca_code; Python's tca.errors and tca.blackboard names):
//   Error
//     MessageError: Timeout, ModuleDied, Refused (Denied), BadData, UnknownMessage,
//                   NoHandler, BadRequest, HandlerFailed, TaskFailed
//     BlackboardError (TCA_E_BLACKBOARD itself): NotFound, Inconsistent, ParseError
//     NotConnected, FormatError, DataError, ZenohError, InvalidArgument, InternalError,
//     OtherError (a kind this library does not know: see kind())

/// A message could not be delivered or answered (Python's tca.errors.MessageError).
class MessageError : public Error {
protected:
    using Error::Error;
};
/// A refusal of the blackboard (Python's tca.blackboard.BlackboardError).
class BlackboardError : public Error {
public:
    explicit BlackboardError(const std::string &message) : Error(TCA_E_BLACKBOARD, message) {}

protected:
    using Error::Error;
};

TCA_HPP_ERROR(Timeout, MessageError, TCA_E_TIMEOUT)
TCA_HPP_ERROR(ModuleDied, MessageError, TCA_E_MODULE_DIED)
TCA_HPP_ERROR(Refused, MessageError, TCA_E_REFUSED)
TCA_HPP_ERROR(Denied, Refused, TCA_E_DENIED)
TCA_HPP_ERROR(BadData, MessageError, TCA_E_BAD_DATA)
TCA_HPP_ERROR(UnknownMessage, MessageError, TCA_E_UNKNOWN_MESSAGE)
TCA_HPP_ERROR(NoHandler, MessageError, TCA_E_NO_HANDLER)
TCA_HPP_ERROR(BadRequest, MessageError, TCA_E_BAD_REQUEST)
TCA_HPP_ERROR(HandlerFailed, MessageError, TCA_E_HANDLER_FAILED)
class Value;
/// Thrown in a goal's or command's handler, it fails the node on purpose (`task_failed`),
/// with `data` (a tca::Value, or anything that makes one) as the failure's data: what a
/// failure handler, Python's TaskFailed.data and Module::node's `failure.data` read.
class TaskFailed : public MessageError {
public:
    explicit TaskFailed(const std::string &message) : MessageError(TCA_E_TASK_FAILED, message) {}
    TaskFailed(const std::string &message, const Value &data);  // defined after Value
    TaskFailed(std::string msg, std::string module, const std::string &message)
        : MessageError(TCA_E_TASK_FAILED, tca_code_name(TCA_E_TASK_FAILED), std::move(msg), std::move(module),
                       message) {}
    /// The attached data (borrowed while the exception lives; NULL if none).
    const tca_value *data() const noexcept { return data_.get(); }

protected:
    using MessageError::MessageError;

private:
    std::shared_ptr<tca_value> data_;  // a copy of the data, freed with tca_value_free
};
TCA_HPP_ERROR(NotFound, BlackboardError, TCA_E_NOT_FOUND)
TCA_HPP_ERROR(Inconsistent, BlackboardError, TCA_E_INCONSISTENT)
TCA_HPP_ERROR(ParseError, BlackboardError, TCA_E_PARSE_ERROR)
TCA_HPP_ERROR(NotConnected, Error, TCA_E_NOT_CONNECTED)
TCA_HPP_ERROR(FormatError, Error, TCA_E_FORMAT)
TCA_HPP_ERROR(DataError, Error, TCA_E_DATA)
TCA_HPP_ERROR(ZenohError, Error, TCA_E_ZENOH)
TCA_HPP_ERROR(InvalidArgument, Error, TCA_E_INVALID_ARGUMENT)
TCA_HPP_ERROR(InternalError, Error, TCA_E_INTERNAL)
TCA_HPP_ERROR(OtherError, Error, TCA_E_OTHER)
#undef TCA_HPP_ERROR

namespace detail {

inline std::string field_text(const char *s, std::size_t cap) {
    std::size_t n = 0;
    while (n < cap && s[n] != '\0') ++n;
    return std::string(s, n);
}

/// Throw the exception of a filled tca_error.
[[noreturn]] inline void raise(const tca_error &e) {
    std::string kind = field_text(e.kind, sizeof e.kind), msg = field_text(e.msg, sizeof e.msg),
                module = field_text(e.module, sizeof e.module), message = field_text(e.message, sizeof e.message);
    if (kind.empty()) kind = tca_code_name(e.code);
    if (message.empty()) message = kind;
    switch (e.code) {
    case TCA_E_TIMEOUT: throw Timeout(e.code, kind, msg, module, message);
    case TCA_E_NOT_FOUND: throw NotFound(e.code, kind, msg, module, message);
    case TCA_E_MODULE_DIED: throw ModuleDied(e.code, kind, msg, module, message);
    case TCA_E_INCONSISTENT: throw Inconsistent(e.code, kind, msg, module, message);
    case TCA_E_REFUSED: throw Refused(e.code, kind, msg, module, message);
    case TCA_E_BAD_DATA: throw BadData(e.code, kind, msg, module, message);
    case TCA_E_NOT_CONNECTED: throw NotConnected(e.code, kind, msg, module, message);
    case TCA_E_UNKNOWN_MESSAGE: throw UnknownMessage(e.code, kind, msg, module, message);
    case TCA_E_NO_HANDLER: throw NoHandler(e.code, kind, msg, module, message);
    case TCA_E_BAD_REQUEST: throw BadRequest(e.code, kind, msg, module, message);
    case TCA_E_HANDLER_FAILED: throw HandlerFailed(e.code, kind, msg, module, message);
    case TCA_E_DENIED: throw Denied(e.code, kind, msg, module, message);
    case TCA_E_PARSE_ERROR: throw ParseError(e.code, kind, msg, module, message);
    case TCA_E_BLACKBOARD: throw BlackboardError(e.code, kind, msg, module, message);
    case TCA_E_TASK_FAILED: throw TaskFailed(e.code, kind, msg, module, message);
    case TCA_E_FORMAT: throw FormatError(e.code, kind, msg, module, message);
    case TCA_E_DATA: throw DataError(e.code, kind, msg, module, message);
    case TCA_E_ZENOH: throw ZenohError(e.code, kind, msg, module, message);
    case TCA_E_INVALID_ARGUMENT: throw InvalidArgument(e.code, kind, msg, module, message);
    case TCA_E_INTERNAL: throw InternalError(e.code, kind, msg, module, message);
    default: throw OtherError(e.code, kind, msg, module, message);
    }
}

/// Throw unless `code` is TCA_OK.
inline void check(int code, const tca_error &e) {
    if (code != TCA_OK) {
        if (e.code == TCA_OK) {  // the call did not fill it (it has no error argument)
            tca_error copy = e;
            copy.code = code;
            raise(copy);
        }
        raise(e);
    }
}

/// Copy `s` into a fixed char field, NUL-terminated, cut at a UTF-8 boundary.
inline void copy_field(char *dst, std::size_t cap, std::string_view s) {
    std::size_t n = s.size() < cap - 1 ? s.size() : cap - 1;
    while (n > 0 && n < s.size() && (static_cast<unsigned char>(s[n]) & 0xC0) == 0x80) --n;
    std::memcpy(dst, s.data(), n);
    dst[n] = '\0';
}

/// A NUL-terminated view of a name: const char* or std::string, without a copy.
class cstr {
public:
    cstr(const char *s) : p_(s ? s : "") {}  // NOLINT: implicit on purpose
    cstr(const std::string &s) : p_(s.c_str()) {}  // NOLINT
    const char *c_str() const noexcept { return p_; }

private:
    const char *p_;
};

template <class T>
constexpr bool is_number = std::is_arithmetic_v<T> && !std::is_same_v<T, bool> && !std::is_same_v<T, char>;

template <class T>
struct always_false : std::false_type {};

}  // namespace detail

// --------------------------------------------------------------------------------- span

/// A non-owning view of contiguous elements (std::span is C++20): `span<const double>`.
template <class T>
class span {
public:
    using element_type = T;
    using value_type = std::remove_cv_t<T>;
    using size_type = std::size_t;
    using iterator = T *;

    constexpr span() noexcept = default;
    constexpr span(T *data, std::size_t size) noexcept : data_(data), size_(size) {}
    /// From any contiguous container with data() and size() (std::vector, std::array, ...).
    template <class C, class = std::enable_if_t<std::is_convertible_v<decltype(std::declval<C &>().data()), T *>>>
    constexpr span(C &c) noexcept(noexcept(c.data())) : data_(c.data()), size_(c.size()) {}
    template <class U, class = std::enable_if_t<std::is_convertible_v<U (*)[], T (*)[]>>>
    constexpr span(const span<U> &o) noexcept : data_(o.data()), size_(o.size()) {}

    constexpr T *data() const noexcept { return data_; }
    constexpr std::size_t size() const noexcept { return size_; }
    constexpr bool empty() const noexcept { return size_ == 0; }
    constexpr T &operator[](std::size_t i) const noexcept { return data_[i]; }
    constexpr T *begin() const noexcept { return data_; }
    constexpr T *end() const noexcept { return data_ + size_; }
    constexpr T &front() const noexcept { return data_[0]; }
    constexpr T &back() const noexcept { return data_[size_ - 1]; }

private:
    T *data_ = nullptr;
    std::size_t size_ = 0;
};

// -------------------------------------------------------------------------------- values

/// The type of a value.
enum class Type {
    null = TCA_NULL,
    boolean = TCA_BOOL,
    integer = TCA_INT,
    uinteger = TCA_UINT,
    floating = TCA_DOUBLE,
    string = TCA_STRING,
    array = TCA_ARRAY,
    object = TCA_STRUCT,
};

inline const char *type_name(Type t) noexcept {
    switch (t) {
    case Type::null: return "null";
    case Type::boolean: return "bool";
    case Type::integer: return "int";
    case Type::uinteger: return "uint";
    case Type::floating: return "double";
    case Type::string: return "string";
    case Type::array: return "array";
    case Type::object: return "struct";
    }
    return "?";
}

namespace detail {
inline std::string a_type(Type t) {
    const std::string n = type_name(t);
    return (n[0] == 'a' || n[0] == 'i' || n[0] == 'u' ? "an " : "a ") + n;
}
}  // namespace detail

class Value;
struct Field;
struct Item;

namespace detail {
// The C readers and builders of numeric arrays, by element type.
template <class T>
struct nums;
#define TCA_HPP_NUMS(T, New, Read)                                                                      \
    template <>                                                                                         \
    struct nums<T> {                                                                                    \
        static tca_value *make(const T *p, std::size_t n) { return New(p, n); }                         \
        static const T *read(const tca_value *v, std::size_t *n) { return Read(v, n); }                 \
    };
TCA_HPP_NUMS(double, tca_value_new_doubles, tca_value_doubles)
TCA_HPP_NUMS(float, tca_value_new_floats, tca_value_floats)
TCA_HPP_NUMS(std::int8_t, tca_value_new_int8s, tca_value_int8s)
TCA_HPP_NUMS(std::uint8_t, tca_value_new_uint8s, tca_value_uint8s)
TCA_HPP_NUMS(std::int16_t, tca_value_new_int16s, tca_value_int16s)
TCA_HPP_NUMS(std::uint16_t, tca_value_new_uint16s, tca_value_uint16s)
TCA_HPP_NUMS(std::int32_t, tca_value_new_int32s, tca_value_int32s)
TCA_HPP_NUMS(std::uint32_t, tca_value_new_uint32s, tca_value_uint32s)
TCA_HPP_NUMS(std::int64_t, tca_value_new_int64s, tca_value_int64s)
TCA_HPP_NUMS(std::uint64_t, tca_value_new_uint64s, tca_value_uint64s)
#undef TCA_HPP_NUMS

// The fixed-width type of the same size and signedness (long long -> int64_t, ...).
template <class T, bool Signed = std::is_signed_v<T>>
struct fixed_int {
    using type = std::conditional_t<sizeof(T) == 1, std::int8_t,
                                    std::conditional_t<sizeof(T) == 2, std::int16_t,
                                                       std::conditional_t<sizeof(T) == 4, std::int32_t, std::int64_t>>>;
};
template <class T>
struct fixed_int<T, false> {
    using type = std::make_unsigned_t<typename fixed_int<T, true>::type>;
};
template <class T>
using fixed_t = std::conditional_t<std::is_floating_point_v<T>,
                                   std::conditional_t<sizeof(T) == sizeof(float), float, double>,
                                   typename fixed_int<T>::type>;

template <class T>
constexpr bool has_nums = is_number<T> && sizeof(T) <= 8 && sizeof(fixed_t<T>) == sizeof(T);

inline tca_value *checked(tca_value *v, const char *what) {
    if (v == nullptr) throw InvalidArgument(std::string("tca: could not make ") + what);
    return v;
}
}  // namespace detail

/// A non-owning, read-only view of a value (like std::string_view): what operator[]
/// returns. Valid while the value it reads lives and is not changed.
class View {
public:
    View() noexcept = default;
    explicit View(const tca_value *p) noexcept : p_(p) {}

    /// The C value read (borrowed).
    const tca_value *c_ptr() const noexcept { return p_; }
    Type type() const noexcept { return static_cast<Type>(tca_value_type(p_)); }
    bool is_null() const noexcept { return type() == Type::null; }
    bool is_bool() const noexcept { return type() == Type::boolean; }
    bool is_int() const noexcept { return type() == Type::integer || type() == Type::uinteger; }
    bool is_number() const noexcept { return is_int() || type() == Type::floating; }
    bool is_string() const noexcept { return type() == Type::string; }
    bool is_array() const noexcept { return type() == Type::array; }
    bool is_object() const noexcept { return type() == Type::object; }
    /// Elements of an array, fields of a struct, bytes of a string; 0 otherwise.
    std::size_t size() const noexcept { return tca_value_len(p_); }
    bool empty() const noexcept { return size() == 0; }

    /// Element `i` of an array (or field `i` of a struct); tca::InvalidArgument if out of range.
    template <class I, std::enable_if_t<std::is_integral_v<I> && !std::is_same_v<I, bool>, int> = 0>
    View operator[](I index) const {
        if constexpr (std::is_signed_v<I>) {
            if (index < 0) throw InvalidArgument("tca: negative index " + std::to_string(index));
        }
        const auto i = static_cast<std::size_t>(index);
        const tca_value *e = tca_value_at(p_, i);
        if (e == nullptr)
            throw InvalidArgument("tca: index " + std::to_string(i) + " is out of range of " + detail::a_type(type()) +
                                  " of size " + std::to_string(size()));
        return View(e);
    }
    /// Field `name` of a struct; tca::InvalidArgument if there is none.
    View operator[](detail::cstr name) const {
        const tca_value *f = tca_value_get(p_, name.c_str());
        if (f == nullptr) {
            if (!is_object())
                throw InvalidArgument(std::string("tca: no field '") + name.c_str() + "': the value is " +
                                      detail::a_type(type()) + ", not a struct");
            throw InvalidArgument(std::string("tca: no field '") + name.c_str() + "' in " + to_json());
        }
        return View(f);
    }
    /// True if this is a struct with field `name`.
    bool contains(detail::cstr name) const noexcept { return tca_value_get(p_, name.c_str()) != nullptr; }
    /// The name of field `i` of a struct.
    std::string_view key(std::size_t i) const {
        const char *k = tca_value_field_name(p_, i);
        if (k == nullptr) throw InvalidArgument("tca: no field " + std::to_string(i) + " in " + detail::a_type(type()));
        return k;
    }
    /// The field names of a struct, in order.
    std::vector<std::string> keys() const {
        std::vector<std::string> out;
        for (std::size_t i = 0; is_object() && i < size(); ++i) out.emplace_back(key(i));
        return out;
    }

    /// The value as T: bool, any integer type (exact, in range), double or float,
    /// std::string, std::string_view (borrowed), std::vector<U> (to_vector<U>()).
    template <class T>
    T as() const {
        using U = std::remove_cv_t<T>;
        if constexpr (std::is_same_v<U, bool>) {
            bool b = false;
            if (!tca_value_as_bool(p_, &b)) wrong("a bool");
            return b;
        } else if constexpr (std::is_integral_v<U>) {
            if constexpr (std::is_unsigned_v<U>) {
                std::uint64_t u = 0;
                if (!tca_value_as_uint(p_, &u) || u > static_cast<std::uint64_t>(std::numeric_limits<U>::max()))
                    wrong("an integer in range of the type asked for");
                return static_cast<U>(u);
            } else {
                std::int64_t i = 0;
                if (!tca_value_as_int(p_, &i) || i < static_cast<std::int64_t>(std::numeric_limits<U>::min()) ||
                    i > static_cast<std::int64_t>(std::numeric_limits<U>::max()))
                    wrong("an integer in range of the type asked for");
                return static_cast<U>(i);
            }
        } else if constexpr (std::is_floating_point_v<U>) {
            double d = 0.0;
            if (!tca_value_as_double(p_, &d)) wrong("a number");
            return static_cast<U>(d);
        } else if constexpr (std::is_same_v<U, std::string_view>) {
            std::size_t n = 0;
            const char *s = tca_value_as_string(p_, &n);
            if (s == nullptr) wrong("a string");
            return std::string_view(s, n);
        } else if constexpr (std::is_same_v<U, std::string>) {
            return std::string(as<std::string_view>());
        } else if constexpr (is_vector<U>::value) {
            return to_vector<typename U::value_type>();
        } else {
            static_assert(detail::always_false<T>::value, "tca::View::as<T>: T must be bool, a number type, "
                                                          "std::string, std::string_view or std::vector");
        }
    }
    /// The value as T, or `fallback` when it is null or not of that type.
    template <class T>
    T as_or(T fallback) const {
        try {
            return as<T>();
        } catch (const InvalidArgument &) {
            return fallback;
        }
    }

    /// A numeric array as contiguous T, borrowed from the value: no copy when it is stored
    /// as T, else converted once (exactly) and kept in the value. tca::InvalidArgument if
    /// this is not an array of numbers that T holds exactly.
    template <class T>
    span<const T> as_span() const {
        static_assert(detail::has_nums<T>, "tca::View::as_span<T>: T must be a number type");
        using F = detail::fixed_t<T>;
        std::size_t n = 0;
        const F *p = detail::nums<F>::read(p_, &n);
        if (p == nullptr) wrong("an array of numbers that fit the type asked for");
        return span<const T>(reinterpret_cast<const T *>(p), n);
    }
    /// An array as a new std::vector<T> (numbers through as_span, else element by element).
    template <class T>
    std::vector<T> to_vector() const {
        if constexpr (detail::has_nums<T>) {
            auto s = as_span<T>();
            return std::vector<T>(s.begin(), s.end());
        } else {
            if (!is_array()) wrong("an array");
            std::vector<T> out;
            out.reserve(size());
            for (std::size_t i = 0; i < size(); ++i) out.push_back((*this)[i].template as<T>());
            return out;
        }
    }

    /// The JSON text of the value.
    std::string to_json() const {
        char *s = tca_value_to_json(p_);
        if (s == nullptr) return p_ == nullptr ? "null" : "<a value with a non-finite number>";
        std::string out(s);
        tca_string_free(s);
        return out;
    }

    /// A deep, owning copy.
    inline Value clone() const;

private:
    template <class V>
    struct is_vector : std::false_type {};
    template <class E, class A>
    struct is_vector<std::vector<E, A>> : std::true_type {};

    [[noreturn]] void wrong(const char *expected) const {
        std::string got = to_json();
        if (got.size() > 200) got = got.substr(0, 200) + "...";
        throw InvalidArgument(std::string("tca: expected ") + expected + ", got " + detail::a_type(type()) + ": " +
                              got);
    }

protected:
    const tca_value *p_ = nullptr;
};

/// An owning value (move-only; clone() copies). Built from nothing (null), bool, any
/// number, a string, a std::vector or tca::span of numbers (one contiguous array), a
/// std::vector of anything else, or `{{"field", value}, ...}` (a struct, fields in order).
class Value : public View {
public:
    /// A field of a struct being built (tca::Field): Value{{"x", 1.0}, {"y", 2.0}}.
    using Field = tca::Field;
    /// An element of an array being built (tca::Item): Value::array({1, "two", 3.0}).
    using Item = tca::Item;

    /// Null.
    Value() : Value(adopt, detail::checked(tca_value_new_null(), "a null")) {}
    Value(std::nullptr_t) : Value() {}  // NOLINT
    template <class T, std::enable_if_t<std::is_same_v<T, bool>, int> = 0>
    Value(T b) : Value(adopt, detail::checked(tca_value_new_bool(b), "a bool")) {}  // NOLINT
    template <class T, std::enable_if_t<std::is_integral_v<T> && !std::is_same_v<T, bool>, int> = 0>
    Value(T i) : Value(adopt, detail::checked(make_int(i), "an integer")) {}  // NOLINT
    template <class T, std::enable_if_t<std::is_floating_point_v<T>, int> = 0>
    Value(T d) : Value(adopt, detail::checked(tca_value_new_double(static_cast<double>(d)), "a double")) {}  // NOLINT
    Value(const char *s)  // NOLINT
        : Value(adopt, detail::checked(s ? tca_value_new_string(s) : nullptr, "a string (not UTF-8?)")) {}
    Value(std::string_view s)  // NOLINT
        : Value(adopt, detail::checked(tca_value_new_string_n(s.data(), s.size()), "a string (not UTF-8?)")) {}
    Value(const std::string &s) : Value(std::string_view(s)) {}  // NOLINT
    /// A contiguous array of numbers (copied once into the value).
    template <class T, std::enable_if_t<detail::has_nums<std::remove_cv_t<T>>, int> = 0>
    Value(span<T> s) : Value(adopt, make_nums(s.data(), s.size())) {}  // NOLINT
    template <class T, class A>
    Value(const std::vector<T, A> &v) : Value(adopt, from_vector(v)) {}  // NOLINT
    /// A struct: Value{{"x", 1.0}, {"y", 2.0}}.
    inline Value(std::initializer_list<Field> fields);

    Value(Value &&o) noexcept : View(o.p_), owned_(o.owned_) { o.p_ = nullptr; o.owned_ = false; }
    Value &operator=(Value &&o) noexcept {
        if (this != &o) {
            reset();
            p_ = o.p_;
            owned_ = o.owned_;
            o.p_ = nullptr;
            o.owned_ = false;
        }
        return *this;
    }
    Value(const Value &) = delete;
    Value &operator=(const Value &) = delete;
    ~Value() { reset(); }

    /// An empty struct.
    static Value object() { return Value(adopt, detail::checked(tca_value_new_struct(), "a struct")); }
    /// A struct with these fields, in order: Value::object({{"x", 1.0}, {"y", 2.0}}).
    static inline Value object(std::initializer_list<Field> fields);
    /// An empty array.
    static Value array() { return Value(adopt, detail::checked(tca_value_new_array(), "an array")); }
    /// An array of these elements: Value::array({1, "two", 3.0}).
    static inline Value array(std::initializer_list<Item> items);
    /// A contiguous array of `n` numbers copied from `data`.
    template <class T>
    static Value numbers(const T *data, std::size_t n) {
        return Value(adopt, make_nums(data, n));
    }
    /// Parse JSON text.
    static Value from_json(detail::cstr json) {
        tca_error err{};
        tca_value *v = tca_value_from_json(json.c_str(), &err);
        if (v == nullptr) detail::check(err.code != TCA_OK ? err.code : TCA_E_INVALID_ARGUMENT, err);
        return Value(adopt, v);
    }
    /// Take ownership of a C value (it must be the caller's, e.g. from tca_query).
    static Value adopt_ptr(tca_value *v) { return Value(adopt, detail::checked(v, "a value from NULL")); }

    /// Set field `name` of this struct (replacing one of that name, else appending).
    Value &set(detail::cstr name, Value v) {
        check_owned();
        tca_error err{};
        tca_error_clear(&err);
        detail::check(tca_value_struct_set(mut(), name.c_str(), v.release()), err);
        return *this;
    }
    /// Append an element to this array.
    Value &push(Value v) {
        check_owned();
        tca_error err{};
        tca_error_clear(&err);
        detail::check(tca_value_array_push(mut(), v.release()), err);
        return *this;
    }
    /// Give up ownership: the caller frees the result with tca_value_free.
    tca_value *release() {
        check_owned();
        tca_value *v = mut();
        p_ = nullptr;
        owned_ = false;
        return v;
    }

private:
    friend class View;
    friend class Module;
    enum adopt_t { adopt };
    enum borrow_t { borrow };
    Value(adopt_t, tca_value *v) noexcept : View(v), owned_(true) {}
    Value(borrow_t, const tca_value *v) noexcept : View(v), owned_(false) {}

    tca_value *mut() const noexcept { return const_cast<tca_value *>(p_); }
    void check_owned() const {
        if (!owned_) throw InvalidArgument("tca: this value is borrowed (a handler's input): clone() it to change it");
    }
    void reset() noexcept {
        if (owned_) tca_value_free(mut());
        p_ = nullptr;
        owned_ = false;
    }

    template <class T>
    static tca_value *make_int(T i) {
        if constexpr (std::is_unsigned_v<T>) {
            return tca_value_new_uint(static_cast<std::uint64_t>(i));
        } else {
            return tca_value_new_int(static_cast<std::int64_t>(i));
        }
    }
    template <class T>
    static tca_value *make_nums(const T *data, std::size_t n) {
        using U = std::remove_cv_t<T>;
        static_assert(detail::has_nums<U>, "tca::Value: a numeric array's elements must be numbers");
        using F = detail::fixed_t<U>;
        return detail::checked(detail::nums<F>::make(reinterpret_cast<const F *>(data), n), "a numeric array");
    }
    template <class T, class A>
    static tca_value *from_vector(const std::vector<T, A> &v) {
        if constexpr (detail::has_nums<T>) {
            return make_nums(v.data(), v.size());
        } else {
            Value arr = array();
            for (const auto &x : v) {
                if constexpr (std::is_base_of_v<View, T>) {
                    arr.push(x.clone());
                } else {
                    arr.push(Value(x));
                }
            }
            return arr.release();
        }
    }

    bool owned_ = false;
};

/// A field of a struct being built: {"x", 1.0}.
struct Field {
    Field(std::string n, Value v) : name(std::move(n)), value(std::move(v)) {}
    std::string name;
    mutable Value value;  // mutable: moved out of the (const) initializer_list
};

/// An element of an array being built: anything a Value is made from.
struct Item {
    template <class T, class = std::enable_if_t<std::is_constructible_v<Value, T &&>>>
    Item(T &&v) : value(std::forward<T>(v)) {}  // NOLINT: implicit on purpose
    mutable Value value;  // mutable: moved out of the (const) initializer_list
};

inline Value Value::object(std::initializer_list<Field> fields) {
    Value st = object();
    for (const Field &f : fields) st.set(f.name, std::move(f.value));
    return st;
}

inline Value Value::array(std::initializer_list<Item> items) {
    Value arr = array();
    for (const Item &x : items) arr.push(std::move(x.value));
    return arr;
}

inline Value::Value(std::initializer_list<Field> fields) : Value(object(fields)) {}

inline Value View::clone() const {
    if (p_ == nullptr) return Value();
    return Value(Value::adopt, detail::checked(tca_value_clone(p_), "a copy"));
}

inline TaskFailed::TaskFailed(const std::string &message, const Value &data)
    : MessageError(TCA_E_TASK_FAILED, message), data_(data.clone().release(), tca_value_free) {}

/// Values compare by their JSON text (structs: field order counts).
inline bool operator==(const View &a, const View &b) { return a.to_json() == b.to_json(); }
inline bool operator!=(const View &a, const View &b) { return !(a == b); }

// ------------------------------------------------------------------------------- formats

/// The codec of the format language (PROTOCOL.md): named formats, encode, decode.
class Formats {
public:
    Formats() : f_(tca_formats_new()) {
        if (f_ == nullptr) throw InternalError("tca: tca_formats_new failed");
    }
    Formats(Formats &&o) noexcept : f_(o.f_) { o.f_ = nullptr; }
    Formats &operator=(Formats &&o) noexcept {
        std::swap(f_, o.f_);
        return *this;
    }
    Formats(const Formats &) = delete;
    Formats &operator=(const Formats &) = delete;
    ~Formats() { tca_formats_free(f_); }

    /// Define named format `name` as `text`.
    Formats &define(detail::cstr name, detail::cstr text) {
        tca_error err{};
        detail::check(tca_formats_define(f_, name.c_str(), text.c_str(), &err), err);
        return *this;
    }
    /// The bytes of `v` by `format`.
    std::vector<std::uint8_t> encode(detail::cstr format, const View &v) const {
        tca_error err{};
        std::uint8_t *bytes = nullptr;
        std::size_t len = 0;
        detail::check(tca_formats_encode(f_, format.c_str(), v.c_ptr(), &bytes, &len, &err), err);
        std::vector<std::uint8_t> out(bytes, bytes + len);
        tca_bytes_free(bytes, len);
        return out;
    }
    /// The value of `len` bytes by `format`.
    Value decode(detail::cstr format, const std::uint8_t *bytes, std::size_t len) const {
        tca_error err{};
        tca_value *out = nullptr;
        detail::check(tca_formats_decode(f_, format.c_str(), bytes, len, &out, &err), err);
        return Value::adopt_ptr(out);
    }
    Value decode(detail::cstr format, const std::vector<std::uint8_t> &bytes) const {
        return decode(format, bytes.data(), bytes.size());
    }
    tca_formats *c_ptr() const noexcept { return f_; }

private:
    tca_formats *f_;
};

// ------------------------------------------------------------------------------- modules

/// The message classes a module handles: m.handle("x", tca::query, ...).
enum Class : int {
    query = TCA_QUERY,
    inform = TCA_INFORM,
    broadcast = TCA_BROADCAST,
    goal = TCA_GOAL,
    command = TCA_COMMAND,
};

/// How to reach central (every field unset: the environment's defaults, see tca.h).
struct Options {
    /// Central's endpoint; unset: $TCA_CENTRAL, else tcp/127.0.0.1:7447.
    std::optional<std::string> endpoint;
    /// Login for a secured central; unset: $TCA_USER (else the module name) / $TCA_PASSWORD.
    std::optional<std::string> user;
    std::optional<std::string> password;
    /// The CA of central's TLS certificate; unset: $TCA_TLS_CA.
    std::optional<std::string> tls_ca;
    /// How many messages the module's handlers handle at once (0: the default, 1).
    unsigned capacity = 0;
    /// Also stop run() when standard input reaches its end (the parent process is gone).
    bool stop_on_stdin_eof = false;
    /// The language the module reports at registration (`tca modules` shows it).
    std::string lang = "c++";
};

/// A blackboard fact.
struct Fact {
    std::string key;
    Value value;
    std::int64_t version = 0;
    double ts = 0.0;
    std::string writer;
    std::string format;
};

/// The bounds the hard constraints put on a key (unset: unbounded on that side).
struct Bounds {
    std::optional<double> lo;
    std::optional<double> hi;
};

/// The blackboard through central: m.bb().set(...). A light handle on its module.
class Blackboard {
public:
    explicit Blackboard(tca_module *m) noexcept : m_(m) {}

    /// The value of `key`; tca::NotFound if there is none.
    Value get(detail::cstr key) const { return fact(key).value; }
    /// The fact of `key` (value, version, time, writer); tca::NotFound if there is none.
    Fact fact(detail::cstr key) const {
        tca_error err{};
        tca_value *f = nullptr;
        detail::check(tca_bb_get(m_, key.c_str(), &f, &err), err);
        return to_fact(Value::adopt_ptr(f));
    }
    /// Write `key` = `v`; the written fact. tca::Inconsistent when the hard constraints
    /// refuse it (what() holds the conflict), tca::Denied outside the module's bb_write.
    Fact set(detail::cstr key, const View &v) const {
        tca_error err{};
        tca_value *f = nullptr;
        detail::check(tca_bb_set(m_, key.c_str(), v.c_ptr(), &f, &err), err);
        return to_fact(Value::adopt_ptr(f));
    }
    template <class T, std::enable_if_t<!std::is_base_of_v<View, std::decay_t<T>>, int> = 0>
    Fact set(detail::cstr key, T &&v) const {
        return set(key, Value(std::forward<T>(v)));
    }
    Fact set(detail::cstr key, std::initializer_list<Value::Field> fields) const {
        return set(key, Value::object(fields));
    }
    /// Add a hard constraint ("rover.speed <= 0.5"); its id. tca::Inconsistent, tca::ParseError.
    std::string constrain(detail::cstr expr) const {
        tca_error err{};
        char *id = nullptr;
        detail::check(tca_bb_constrain(m_, expr.c_str(), &id, &err), err);
        std::string out = id ? id : "";
        tca_string_free(id);
        return out;
    }
    /// Retract constraint `id`.
    void retract(detail::cstr id) const {
        tca_error err{};
        detail::check(tca_bb_retract(m_, id.c_str(), &err), err);
    }
    /// Delete fact `key`.
    void erase(detail::cstr key) const {
        tca_error err{};
        detail::check(tca_bb_delete(m_, key.c_str(), &err), err);
    }
    /// The feasible interval of `key` under the hard constraints.
    Bounds bounds(detail::cstr key) const {
        tca_error err{};
        double lo = 0, hi = 0;
        bool has_lo = false, has_hi = false;
        detail::check(tca_bb_bounds(m_, key.c_str(), &lo, &hi, &has_lo, &has_hi, &err), err);
        Bounds b;
        if (has_lo) b.lo = lo;
        if (has_hi) b.hi = hi;
        return b;
    }
    /// Any blackboard operation with a JSON object body (`query`, `history`, `solve`, ...).
    Value request(detail::cstr op, const View &body) const {
        tca_error err{};
        tca_value *out = nullptr;
        detail::check(tca_bb_request(m_, op.c_str(), body.c_ptr(), &out, &err), err);
        return Value::adopt_ptr(out);
    }
    Value request(detail::cstr op, std::initializer_list<Value::Field> body = {}) const {
        return request(op, Value::object(body));
    }

private:
    static Fact to_fact(Value f) {
        Fact out;
        if (f.contains("key")) out.key = f["key"].as_or<std::string>("");
        if (f.contains("value")) out.value = f["value"].clone();
        if (f.contains("version")) out.version = f["version"].as_or<std::int64_t>(0);
        if (f.contains("ts")) out.ts = f["ts"].as_or<double>(0.0);
        if (f.contains("writer")) out.writer = f["writer"].as_or<std::string>("");
        if (f.contains("format")) out.format = f["format"].as_or<std::string>("");
        return out;
    }
    tca_module *m_;
};

/// What a handler may ask about the message it handles (on the handler's own thread).
namespace this_handler {
/// The sending module's name ("" outside a handler).
inline std::string sender() { return tca_handler_sender(); }
/// The task node a goal's or command's handler handles (0 otherwise).
inline std::uint64_t node() noexcept { return tca_handler_node(); }
/// True once central killed the node being handled: stop soon.
inline bool killed() noexcept { return tca_handler_killed(); }
/// True while central holds the node being handled suspended.
inline bool suspended() noexcept { return tca_handler_suspended(); }
}  // namespace this_handler

/// A tca module (RAII over tca_module): handlers, messages, the blackboard, the run loop.
/// Move-only; the destructor withdraws it from central and frees it.
class Module {
public:
    /// A new module `name` (no I/O until connect() or run()).
    explicit Module(const std::string &name, const Options &opts = {}) {
        tca_error err{};
        auto opt = [](const std::optional<std::string> &s) { return s ? s->c_str() : nullptr; };
        m_ = tca_module_new_lang(name.c_str(), opts.lang.c_str(), opt(opts.endpoint), opt(opts.user),
                                 opt(opts.password), opt(opts.tls_ca), &err);
        if (m_ == nullptr) detail::check(err.code != TCA_OK ? err.code : TCA_E_INTERNAL, err);
        if (opts.capacity > 0) {
            try {
                resource(name, opts.capacity);
            } catch (...) {
                tca_module_free(m_);
                throw;
            }
        }
        if (opts.stop_on_stdin_eof) tca_module_stop_on_stdin_eof(m_);
    }
    Module(Module &&o) noexcept : m_(o.m_), handlers_(std::move(o.handlers_)) { o.m_ = nullptr; }
    Module &operator=(Module &&o) noexcept {
        if (this != &o) {
            destroy();
            m_ = o.m_;
            handlers_ = std::move(o.handlers_);
            o.m_ = nullptr;
        }
        return *this;
    }
    Module(const Module &) = delete;
    Module &operator=(const Module &) = delete;
    /// Close (withdraw from central) and free. Never throws.
    ~Module() { destroy(); }

    std::string name() const { return tca_module_name(m_); }
    /// Central's endpoint.
    std::string address() const { return tca_module_address(m_); }
    bool connected() const noexcept { return tca_module_is_connected(m_); }
    /// The C handle (borrowed: valid while this Module lives).
    tca_module *c_ptr() const noexcept { return m_; }

    /// Create or resize resource `name` (the module's own is named like the module).
    Module &resource(detail::cstr name, unsigned capacity) {
        tca_error err{};
        detail::check(tca_module_resource(live(), name.c_str(), capacity, &err), err);
        return *this;
    }
    /// A named format its messages may refer to: define_format("Point", "{x: double, y: double}").
    Module &define_format(detail::cstr name, detail::cstr format) {
        tca_error err{};
        detail::check(tca_module_define_format(live(), name.c_str(), format.c_str(), &err), err);
        return *this;
    }

    /// Handle message `name` of class `cls` with `fn` (see the rules at the top);
    /// `format` / `reply_format`: format texts ("" : no data). `inline_handler`: run on
    /// zenoh's network thread (quick handlers only: no messages, no blackboard).
    template <class F>
    Module &handle(detail::cstr name, Class cls, detail::cstr format, detail::cstr reply_format, F &&fn,
                   bool inline_handler = false) {
        return add_handler(nullptr, name, cls, format, reply_format, std::forward<F>(fn), inline_handler);
    }
    /// handle() on resource `resource` (made with resource(); the module's own is named like
    /// the module): at most its capacity of the messages of all handlers on it run at once,
    /// the others wait in central's queue.
    template <class F>
    Module &handle_on(detail::cstr resource, detail::cstr name, Class cls, detail::cstr format,
                      detail::cstr reply_format, F &&fn) {
        return add_handler(resource.c_str(), name, cls, format, reply_format, std::forward<F>(fn), false);
    }
    template <class F>
    Module &handle_query(detail::cstr name, detail::cstr format, detail::cstr reply_format, F &&fn) {
        return handle(name, Class::query, format, reply_format, std::forward<F>(fn));
    }
    template <class F>
    Module &handle_inform(detail::cstr name, detail::cstr format, F &&fn) {
        return handle(name, Class::inform, format, "", std::forward<F>(fn));
    }
    template <class F>
    Module &handle_broadcast(detail::cstr name, detail::cstr format, F &&fn) {
        return handle(name, Class::broadcast, format, "", std::forward<F>(fn));
    }
    template <class F>
    Module &handle_goal(detail::cstr name, detail::cstr format, F &&fn) {
        return handle(name, Class::goal, format, "", std::forward<F>(fn));
    }
    template <class F>
    Module &handle_command(detail::cstr name, detail::cstr format, F &&fn) {
        return handle(name, Class::command, format, "", std::forward<F>(fn));
    }

    /// Connect to central and register (waits for central up to $TCA_CONNECT_TIMEOUT s).
    Module &connect() {
        tca_error err{};
        detail::check(tca_module_connect(live(), &err), err);
        return *this;
    }
    /// Serve until stop() (any thread, also a handler) or SIGINT/SIGTERM, then close.
    void run() {
        tca_error err{};
        detail::check(tca_module_run(live(), &err), err);
    }
    /// Make run() return. Safe from any thread and from a handler.
    void stop() noexcept { tca_module_stop(m_); }
    /// Withdraw from central and close the session (safe twice).
    void close() noexcept { tca_module_close(m_); }

    /// Query `name` and wait at most `timeout_s` seconds (<= 0: the default, 10 s).
    Value query(detail::cstr name, const View &data, double timeout_s = 0.0) {
        tca_error err{};
        tca_value *reply = nullptr;
        detail::check(tca_query(live(), name.c_str(), data.c_ptr(), timeout_s, &reply, &err), err);
        return reply ? Value::adopt_ptr(reply) : Value();
    }
    Value query(detail::cstr name) { return query(name, View(), 0.0); }
    Value query(detail::cstr name, std::initializer_list<Value::Field> data, double timeout_s = 0.0) {
        return query(name, Value::object(data), timeout_s);
    }
    template <class T, std::enable_if_t<!std::is_base_of_v<View, std::decay_t<T>>, int> = 0>
    Value query(detail::cstr name, T &&data, double timeout_s = 0.0) {
        return query(name, Value(std::forward<T>(data)), timeout_s);
    }

    /// Send inform `name` (returns once sent).
    void inform(detail::cstr name, const View &data = View()) {
        tca_error err{};
        detail::check(tca_inform(live(), name.c_str(), data.c_ptr(), &err), err);
    }
    void inform(detail::cstr name, std::initializer_list<Value::Field> data) { inform(name, Value::object(data)); }
    template <class T, std::enable_if_t<!std::is_base_of_v<View, std::decay_t<T>>, int> = 0>
    void inform(detail::cstr name, T &&data) {
        inform(name, Value(std::forward<T>(data)));
    }

    /// Broadcast `name` to every subscriber.
    void broadcast(detail::cstr name, const View &data = View()) {
        tca_error err{};
        detail::check(tca_broadcast(live(), name.c_str(), data.c_ptr(), &err), err);
    }
    void broadcast(detail::cstr name, std::initializer_list<Value::Field> data) {
        broadcast(name, Value::object(data));
    }
    template <class T, std::enable_if_t<!std::is_base_of_v<View, std::decay_t<T>>, int> = 0>
    void broadcast(detail::cstr name, T &&data) {
        broadcast(name, Value(std::forward<T>(data)));
    }

    /// The blackboard, through central.
    Blackboard bb() { return Blackboard(live()); }

    /// Where a goal or command is posted: `current` (the node being handled on this
    /// thread, inside a goal's or command's handler; else a new tree), `new_tree`, or a node id.
    static constexpr std::int64_t current = -1;
    static constexpr std::int64_t new_tree = 0;

    /// Post goal `name` (handled by whichever module); its task node id.
    std::uint64_t expand_goal(detail::cstr name, const View &data = View(), std::int64_t parent = current) {
        tca_error err{};
        std::uint64_t node = 0;
        detail::check(tca_expand_goal(live(), name.c_str(), data.c_ptr(), parent, &node, &err), err);
        return node;
    }
    template <class T, std::enable_if_t<!std::is_base_of_v<View, std::decay_t<T>>, int> = 0>
    std::uint64_t expand_goal(detail::cstr name, T &&data, std::int64_t parent = current) {
        return expand_goal(name, Value(std::forward<T>(data)), parent);
    }
    /// Post command `name`; its task node id.
    std::uint64_t execute_command(detail::cstr name, const View &data = View(), std::int64_t parent = current) {
        tca_error err{};
        std::uint64_t node = 0;
        detail::check(tca_execute_command(live(), name.c_str(), data.c_ptr(), parent, &node, &err), err);
        return node;
    }
    template <class T, std::enable_if_t<!std::is_base_of_v<View, std::decay_t<T>>, int> = 0>
    std::uint64_t execute_command(detail::cstr name, T &&data, std::int64_t parent = current) {
        return execute_command(name, Value(std::forward<T>(data)), parent);
    }
    /// Block until task node `node` ends (at most `timeout_s` s; <= 0: an hour); its node
    /// document. tca::TaskFailed if it failed (its data() is the failure's data, if the
    /// failing handler attached some), tca::Timeout if it did not end in time.
    Value wait(std::uint64_t node, double timeout_s = 0.0) {
        tca_error err{};
        tca_value *doc = nullptr;
        int rc = tca_task_wait(live(), node, timeout_s, &doc, &err);
        if (rc == TCA_E_TASK_FAILED) {  // the failure's data is in the node's document
            std::optional<Value> failed;
            try {
                failed = this->node(node);
            } catch (const Error &) {  // gone already (pruned): the failure without its data
            }
            if (failed && failed->contains("failure") && (*failed)["failure"].contains("data") &&
                !(*failed)["failure"]["data"].is_null())
                throw TaskFailed(detail::field_text(err.message, sizeof err.message),
                                 (*failed)["failure"]["data"].clone());
        }
        detail::check(rc, err);
        return doc ? Value::adopt_ptr(doc) : Value();
    }
    /// The node document of task node `node` (`state`, `name`, `intervals`, ..., and for a
    /// failed node `failure`: `kind`, `reason`, `data`). tca::NotFound if there is none.
    Value node(std::uint64_t node_id) {
        tca_error err{};
        tca_value *doc = nullptr;
        detail::check(tca_task_node(live(), node_id, &doc, &err), err);
        return Value::adopt_ptr(doc);
    }

private:
    // A handler the module owns: the user's callable behind one virtual call.
    struct Handler {
        virtual ~Handler() = default;
        virtual std::optional<Value> call(const Value &in) = 0;
    };
    template <class Fn>
    struct HandlerOf final : Handler {
        template <class G>
        explicit HandlerOf(G &&g) : f(std::forward<G>(g)) {}
        std::optional<Value> call(const Value &in) override {
            if constexpr (std::is_invocable_v<Fn &, const Value &>) {
                return result(f, in);
            } else {
                (void)in;
                return result(f);
            }
        }
        Fn f;
    };

    tca_module *live() const {
        if (m_ == nullptr) throw InvalidArgument("tca: this Module was moved from");
        return m_;
    }

    void destroy() noexcept {
        if (m_ != nullptr) {
            tca_module_close(m_);
            tca_module_free(m_);  // no callback runs after this returned
            m_ = nullptr;
        }
        handlers_.clear();
    }

    // The user's callable's result as an optional Value (nullopt: no data).
    template <class Fn, class... A>
    static std::optional<Value> result(Fn &f, A &&...a) {
        using R = std::invoke_result_t<Fn &, A...>;
        if constexpr (std::is_void_v<R>) {
            std::invoke(f, std::forward<A>(a)...);
            return std::nullopt;
        } else if constexpr (std::is_same_v<std::decay_t<R>, View>) {
            return std::invoke(f, std::forward<A>(a)...).clone();
        } else if constexpr (std::is_same_v<std::decay_t<R>, Value>) {
            return std::optional<Value>(std::invoke(f, std::forward<A>(a)...));
        } else {
            static_assert(std::is_constructible_v<Value, R>,
                          "tca::Module::handle: the handler's result must make a tca::Value");
            return std::optional<Value>(Value(std::invoke(f, std::forward<A>(a)...)));
        }
    }

    static void fail(tca_error *err, int code, std::string_view what) noexcept {
        if (err == nullptr) return;
        err->code = code;
        detail::copy_field(err->kind, sizeof err->kind, tca_code_name(code));
        detail::copy_field(err->message, sizeof err->message, what);
    }

    template <class F>
    Module &add_handler(const char *resource, detail::cstr name, Class cls, detail::cstr format,
                        detail::cstr reply_format, F &&fn, bool inline_handler) {
        using Fn = std::decay_t<F>;
        static_assert(std::is_invocable_v<Fn &, const Value &> || std::is_invocable_v<Fn &>,
                      "tca::Module::handle: the handler must be callable with (const tca::Value&) or ()");
        std::unique_ptr<Handler> h = std::make_unique<HandlerOf<Fn>>(std::forward<F>(fn));
        tca_error err{};
        const unsigned flags = inline_handler ? TCA_HANDLE_INLINE : TCA_HANDLE_DEFAULT;
        detail::check(tca_module_handle_on(live(), resource, name.c_str(), static_cast<int>(cls), format.c_str(),
                                           reply_format.c_str(), flags, &Module::trampoline, h.get(), &err),
                      err);
        handlers_.push_back(std::move(h));
        return *this;
    }

    // what() may start with the kind ("timeout: ..."): the library puts it back itself
    static std::string_view strip_kind(const Error &e) noexcept {
        std::string_view what = e.what(), kind = e.kind();
        if (what.size() > kind.size() + 2 && what.substr(0, kind.size()) == kind && what.substr(kind.size(), 2) == ": ")
            what.remove_prefix(kind.size() + 2);
        return what;
    }

    // The C callback: no exception leaves it.
    static int trampoline(const tca_value *input, tca_value **out, tca_error *err, void *user_data) noexcept {
        try {
            auto *h = static_cast<Handler *>(user_data);
            const Value in(Value::borrow, input);
            std::optional<Value> r = h->call(in);
            if (r && out != nullptr) *out = r->release();
            return 0;
        } catch (const TaskFailed &e) {
            // the node fails on purpose; its data goes in *out (the library takes a copy)
            if (e.data() != nullptr && out != nullptr) *out = tca_value_clone(e.data());
            fail(err, TCA_E_TASK_FAILED, strip_kind(e));
        } catch (const Error &e) {
            fail(err, e.code() == TCA_OK ? TCA_E_HANDLER_FAILED : e.code(), strip_kind(e));
        } catch (const std::exception &e) {
            fail(err, TCA_E_HANDLER_FAILED, e.what());
        } catch (...) {
            fail(err, TCA_E_HANDLER_FAILED, "the C++ handler threw something that is not a std::exception");
        }
        return 1;
    }

    tca_module *m_ = nullptr;
    std::vector<std::unique_ptr<Handler>> handlers_;
};

}  // namespace tca

#endif  // TCA_HPP
